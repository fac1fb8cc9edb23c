"""Leaders mode on the server: the followers' bound in the certificate, refusals, the plan
document's leaders section (re-derived, never trusted)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from service.errors import ScenarioError
from service.pipeline import certify_document, plan_scenario, plan_to_document

ROOT = Path(__file__).resolve().parents[2]


def _scenario(name: str, **leaders) -> dict:
    sc = json.loads((ROOT / "examples" / name).read_text())
    sc["mode"] = "leaders"
    if leaders:
        sc["leaders"] = leaders
    return sc


def test_the_case_study_is_certified_with_the_followers_budget() -> None:
    p = plan_scenario(_scenario("paper_case_study.json"))
    lp = p.leaders
    assert p.certificate.ok and lp is not None
    assert lp.agents == (0, 3, 12, 15) and lp.amplification == pytest.approx(3.0)
    assert lp.horizon_s == pytest.approx(0.05)
    assert lp.extrapolation_m == pytest.approx(lp.accel_bound_mps2 * 0.05**2)
    assert lp.follower_budget_m == pytest.approx(
        lp.tracking_error_m + lp.amplification * lp.extrapolation_m, abs=1e-8
    )
    # the separation is proven with that budget: sigma_min x spacing - 2 x budget
    assert p.certificate.min_separation_m == pytest.approx(0.3 - 2 * lp.follower_budget_m, abs=1e-6)


def test_a_bound_that_does_not_fit_is_refused_with_what_would_shrink_it() -> None:
    p = plan_scenario(_scenario("paper_case_study_3d.json"))  # 4 leaders: amplification 3
    assert not p.certificate.ok
    v = p.certificate.violations[0]
    assert v.constraint == "separation" and "leaders.latency_s" in v.fix
    three = plan_scenario(_scenario("paper_case_study_3d.json", count=3))
    assert three.certificate.ok and three.leaders.amplification == pytest.approx(2.0)


def test_leaders_without_leaders_mode_and_impossible_counts_are_refused() -> None:
    sc = json.loads((ROOT / "examples" / "paper_case_study.json").read_text())
    sc["leaders"] = {"count": 3}
    with pytest.raises(ScenarioError, match="leaders"):
        plan_scenario(sc)
    with pytest.raises(ScenarioError, match=r"leaders\.count"):
        plan_scenario(_scenario("paper_case_study.json", count=5))


def test_a_plan_whose_leaders_section_was_edited_fails_its_certificate() -> None:
    doc = plan_to_document(plan_scenario(_scenario("paper_case_study.json")))
    assert certify_document(doc).ok
    doc["leaders"]["horizon_s"] = 0.01  # a smaller bound than the stream allows
    cert = certify_document(doc)
    assert not cert.ok and cert.violations[-1].constraint == "leaders"
