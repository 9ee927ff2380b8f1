"""analysis.claims: each claim holds on its case, and fails on a trajectory that breaks it."""

import dataclasses

from impact_sim_ros.analysis import claims
from impact_sim_ros.analysis.impacts import simulation_impacts
from impact_sim_ros.model.scenario import preset
from impact_sim_ros.model.simulation import simulate
import numpy as np
import pytest


@pytest.fixture(scope='module')
def runs():
    return {case: simulate(preset(case), duration=20.0, output_rate=1000.0)
            for case in range(1, 6)}


def growing(result, rate=1e-3):
    """Return ``result`` with V rising by ``rate`` V(0) per second: no stable loop does that."""
    return dataclasses.replace(result, V=result.V * (1.0 + rate * result.t))


def returning(result):
    """Return ``result`` with one contact sample flagged noncontact: a return at u > 0 next."""
    contact = result.contact.copy()
    inside = np.flatnonzero(contact[:-2] & contact[1:-1] & contact[2:])[5] + 1
    contact[inside] = False
    return dataclasses.replace(result, contact=contact)


HOLDS = [
    ('v_conserved', lambda r: claims.v_conserved(1, r[1])),
    ('periodic', lambda r: claims.periodic(1, r[1])),
    ('v_never_increases', lambda r: claims.v_never_increases(3, r[3])),
    ('lossless_between_contacts', lambda r: claims.lossless_between_contacts(2, r[2])),
    ('ratio_rounds_to', lambda r: claims.ratio_rounds_to(2, r[2])),
    ('ratio_below', lambda r: claims.ratio_below(4, r[4])),
    ('faster_with_larger_p', lambda r: claims.faster_with_larger_p(3, r[3], 4, r[4])),
    ('still_bouncing', lambda r: claims.still_bouncing(3, r[3])),
    ('permanent_contact_within', lambda r: claims.permanent_contact_within(5, r[5])),
    ('at_equilibrium', lambda r: claims.at_equilibrium(5, r[5])),
    ('force_settles', lambda r: claims.force_settles(5, r[5])),
    ('free_collision', lambda r: claims.free_collision(2, r[2].scenario, 0.5)),
    ('restitution_close', lambda r: claims.restitution_close(2, simulation_impacts(r[2]))),
    ('restitution_below', lambda r: claims.restitution_below(3, simulation_impacts(r[3]))),
]

BREAKS = [
    ('V grows', lambda r: claims.v_conserved(1, growing(r[1]))),
    ('tolerance below the drift', lambda r: claims.v_conserved(1, r[1], tolerance=1e-12)),
    ('spread tolerance too tight', lambda r: claims.periodic(1, r[1], spread=1e-3)),
    ('V grows between samples', lambda r: claims.v_never_increases(3, growing(r[3]))),
    ('a return into contact at u > 0', lambda r: claims.v_never_increases(3, returning(r[3]))),
    ('dampers lose V between contacts', lambda r: claims.lossless_between_contacts(3, r[3])),
    ('an elastic contact stabilises nothing', lambda r: claims.lossless_between_contacts(
        1, r[1])),
    ('case 3 is not near 0.1', lambda r: claims.ratio_rounds_to(3, r[3])),
    ('case 2 does not settle', lambda r: claims.ratio_below(2, r[2])),
    ('the order swapped', lambda r: claims.faster_with_larger_p(4, r[4], 3, r[3])),
    ('case 5 stays in contact', lambda r: claims.still_bouncing(5, r[5])),
    ('case 3 never stays', lambda r: claims.permanent_contact_within(3, r[3])),
    ('too early a bound', lambda r: claims.permanent_contact_within(5, r[5], bound=0.5)),
    ('x1 off the equilibrium', lambda r: claims.at_equilibrium(
        5, dataclasses.replace(r[5], x1=r[5].x1 + 0.01))),
    ('force share too tight', lambda r: claims.force_settles(5, r[5], share=1e-4)),
    ('tolerance below the integrator', lambda r: claims.free_collision(
        2, r[2].scenario, 0.5, tolerance=1e-15)),
    ('damped impacts are not close', lambda r: claims.restitution_close(
        3, simulation_impacts(r[3]))),
    ('springs lift e above (A16)', lambda r: claims.restitution_below(
        1, simulation_impacts(r[1]))),
]


@pytest.mark.parametrize('name, evaluate', HOLDS, ids=[name for name, _ in HOLDS])
def test_claim_holds_on_its_case(runs, name, evaluate):
    claim = evaluate(runs)
    assert claim.passed, f'{claim.statement}: {claim.measured} ({claim.tolerance})'
    assert claim.measured and claim.tolerance and claim.why


@pytest.mark.parametrize('name, evaluate', BREAKS, ids=[name for name, _ in BREAKS])
def test_claim_fails_when_broken(runs, name, evaluate):
    claim = evaluate(runs)
    assert not claim.passed, f'{name}: {claim.measured} passed {claim.tolerance}'


def test_contact_loss_is_the_whole_drop_of_an_undamped_case(runs):
    result = runs[2]
    np.testing.assert_allclose(claims.contact_loss(result), result.V[0] - result.V[-1],
                               rtol=1e-4)
