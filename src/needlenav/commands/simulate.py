"""``needlenav simulate``: a simulated insertion as log.csv, truth.csv and params.toml (CONTRACTS §4)."""

from __future__ import annotations

import argparse

from ..errors import BadInputError
from ._common import parse_integer, parse_number


def register(subparsers) -> None:
    from ..estimation.registry import MODELS

    profiles = "; ".join(m.profile_help for m in MODELS.values())
    p = subparsers.add_parser(
        "simulate", help="simulate a needle insertion (log, truth, parameters)",
        description=("Simulate an insertion of a steerable needle with torsion and noisy EM "
                     "sensors; writes DIR/log.csv, DIR/truth.csv and DIR/params.toml. "
                     f"Profiles: {profiles}."),
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", required=True, help=f"needle model: {', '.join(MODELS)}")
    p.add_argument("--profile", default=None,
                   help="insertion profile (default p1, or the model's first profile)")
    p.add_argument("--sigma", default="0.07", help="sensor noise std per axis, mm (default 0.07)")
    p.add_argument("--seed", default="0", help="random seed (default 0)")
    p.add_argument("--out", required=True, help="output folder")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..estimation.registry import get_model
    from ..io.atomic import staged_directory
    from ..io.estimate_csv import write_track
    from ..io.insertion_log import write_insertion_log
    from ..io.params import write_params

    model = get_model(args.model)
    profile = args.profile
    if profile is None:
        profile = "p1" if "p1" in model.profiles else model.profiles[0]
    if profile not in model.profiles:
        raise BadInputError(f"--profile: unknown {model.name} profile {profile!r} "
                            f"(known: {', '.join(model.profiles)})")
    sigma = parse_number(args.sigma, "--sigma")
    if sigma < 0:
        raise BadInputError(f"--sigma: must be >= 0, got {sigma:g}")
    seed = parse_integer(args.seed, "--seed", minimum=0)
    sim = model.simulate(profile, sigma, seed)
    with staged_directory(args.out) as stage:
        write_insertion_log(stage / "log.csv", sim.log)
        write_track(stage / "truth.csv", sim.truth, truth=True)
        write_params(stage / "params.toml", sim.params)
    return 0
