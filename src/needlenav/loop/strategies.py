"""The five steering strategies of the closed loop (CONTRACTS §6), as data.

| strategy | steering from | pose used by the controller | k in the inversion | replans |
|---|---|---|---|---|
| ``open`` | the plan's offsets along depth (no feedback) | — | nominal | no |
| ``feedback-no-roll`` | the estimate | EKF positions and heading, torsion taken as zero | EKF's k_hat | no |
| ``feedback-geometric`` | the estimate | the thesis's geometric pose from the sensors | nominal | no |
| ``feedback`` | the estimate | the EKF's full pose (torsion included) | EKF's k_hat | no |
| ``replan`` | the estimate | as ``feedback`` | EKF's k_hat | yes (:mod:`.replan`) |

Every strategy runs the same on-line EKF (k estimated on line) for ``est.csv`` — the file
``needlenav estimate`` reproduces from ``log.csv`` and ``params.toml`` — and for the stopping
rule of every strategy; ``feedback-geometric`` steers on the geometric pose
(``make_online(..., "geometric")``), computed beside it.

Every feedback strategy steers with the same controller (the receding horizon of
:mod:`needlenav.loop.predictive`): they differ in the pose it is given (and ``replan`` in
the scene it knows: its horizon also keeps the predicted leading tip a margin from the
obstacles, and it replans the path, :mod:`needlenav.loop.replan`).

``open``'s offsets (:func:`needlenav.loop.navigator.open_loop_schedule`): the offsets that
controller commands when it follows the plan in the *nominal* model (no mismatch, the
nominal torsion law) knowing the nominal needle's exact pose — replayed against the
commanded rear depth, with no feedback.
"""

from __future__ import annotations

from dataclasses import dataclass

from ..errors import BadInputError


@dataclass(frozen=True)
class Strategy:
    name: str
    feedback: bool
    control_estimator: str | None   # online estimator the controller steers from (None: open loop)
    use_roll: bool
    use_k_hat: bool
    replan: bool
    description: str


STRATEGIES = {s.name: s for s in (
    Strategy("open", False, None, True, False, False, "the plan's offsets along depth, no feedback"),
    Strategy("feedback-no-roll", True, "ekf", False, True, False,
             "feedback on the EKF's positions and heading, torsion taken as zero"),
    Strategy("feedback-geometric", True, "geometric", True, False, False,
             "feedback on the thesis's geometric pose from the sensors"),
    Strategy("feedback", True, "ekf", True, True, False, "feedback on the EKF's full pose, k estimated on line"),
    Strategy("replan", True, "ekf", True, True, True,
             "feedback + replanning from the estimated pose with a clearance margin"),
)}
DEFAULT_STRATEGY = "replan"


def get_strategy(name: str) -> Strategy:
    if name not in STRATEGIES:
        raise BadInputError(f"unknown strategy {name!r} (known: {', '.join(STRATEGIES)})")
    return STRATEGIES[name]
