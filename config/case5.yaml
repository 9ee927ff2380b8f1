# impact_sim_ros scenario: case5
plant:
  ros__parameters:
    m1: 1.0
    k1: 10.0
    c1: 0.2
    m2: 10.0
    k2: 300.0
    c2: 0.5
    H: 10000.0
    p: 0.1
    x1_0: -0.1
    v1_0: 0.0
    x2_0: 0.0
    v2_0: 0.0
controller:
  ros__parameters:
    Kp: 15.0
    Kv: 3.0
    Kf: 0.0
    xd: 0.3
