# impact_sim_ros scenario: case2
plant:
  ros__parameters:
    m1: 1.0
    k1: 10.0
    c1: 0.0
    m2: 10.0
    k2: 300.0
    c2: 0.0
    H: 10000.0
    p: 1.0
    x1_0: -0.1
    v1_0: 0.0
    x2_0: 0.0
    v2_0: 0.0
controller:
  ros__parameters:
    Kp: 15.0
    Kv: 0.0
    Kf: 0.0
    xd: 0.0
