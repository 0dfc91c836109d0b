"""ClosedLoopRun: one run record plus its controller's part, written as the flat summary.json."""

import json

from mpc.loop import ClosedLoopRun, MPCPart, PLawPart

RUN = dict(lift_ratio=0.1, residual_ratio=0.2, lift_amplitude=0.01, lift_amplitude_reference=0.1, residual_mean=1.0,
           residual_mean_reference=5.0, max_abs_u=0.42, steps=14, window=14, cd_mean=1.3, cd_mean_reference=1.4,
           u_mean=0.001, abs_u_mean=0.2, cl_mean=0.0, cl_mean_reference=0.01, verdict="suppresses", cd_base=1.2,
           drag_share=0.5, u2_mean=0.05, bound_fraction=0.0, out="o",
           episode="o/episode.h5", reference="r.h5", solver_ms_per_interval=3.0, wall_s=1.0, policy={"kind": "x"})
MPC = dict(controller_ms_per_step=2.0, qp_ms_median=0.1, qp_failures=0, model="m", plugin="qpoases", goal="g.h5",
           start="s.h5", qp_failure_log=[{"interval": 3, "status": "x"}], setup_ms=5.0)
PLAW = dict(probe_xy=[2.14, 0.02], gain=0.4, every_step=False, lag=1)


def test_summary_json_is_flat_with_the_controllers_fields_in_place():
    """The record's keys in the order summary.json has always had: the run's, the controller's, figures."""
    base = ClosedLoopRun(**RUN)
    assert list(base.to_dict()) == [*RUN, "figures"] and base.to_dict()["figures"] == []
    mpc = ClosedLoopRun(**RUN, controller=MPCPart(**MPC), figures=["a.png"])
    assert mpc.to_dict() == {**RUN, **MPC, "figures": ["a.png"]}
    assert list(mpc.to_dict()) == [*RUN, *MPC, "figures"]
    plaw = ClosedLoopRun(**RUN, controller=PLawPart(**PLAW))
    assert list(plaw.to_dict()) == [*RUN, *PLAW, "figures"] and plaw.to_dict()["gain"] == 0.4
    assert "gain" not in mpc.to_dict() and "model" not in plaw.to_dict()
    json.dumps(mpc.to_dict())  # plain JSON, nothing nested but the policy and the failure log
