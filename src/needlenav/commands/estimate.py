"""``needlenav estimate``: filter an insertion log into tip poses, EST.csv (CONTRACTS §4)."""

from __future__ import annotations

import sys

import numpy as np

from ..errors import BadInputError
from ._common import parse_integer


def register(subparsers) -> None:
    from ..estimation.registry import FILTER_NAMES

    p = subparsers.add_parser(
        "estimate", help="estimate the needle tip poses from an insertion log",
        description=("Estimate each segment's tip pose (position, orientation, torsion) from "
                     "the encoder lengths and EM sensor positions of LOG.csv with the model "
                     "and filter settings of PARAMS.toml; writes EST.csv."))
    p.add_argument("--params", required=True, help="PARAMS.toml")
    p.add_argument("--log", required=True, help="LOG.csv")
    p.add_argument("--filter", default="ekf",
                   help=(f"filter: {', '.join(FILTER_NAMES)} (default ekf). ekf uses the sensor "
                         "positions only; ekf-gated (the EKF gated per sensor), ukf and pf also use "
                         "the 5-DoF sensor axes (s<i>_ux..s<i>_uz) when the log has them"))
    p.add_argument("--seed", default="0", help="random seed for sampling filters (default 0)")
    p.add_argument("--out", required=True, help="output EST.csv")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..estimation.registry import FILTER_NAMES, get_model, make_filter
    from ..io.estimate_csv import write_track
    from ..io.insertion_log import read_insertion_log
    from ..io.params import read_params

    seed = parse_integer(args.seed, "--seed", minimum=0)
    if args.filter not in FILTER_NAMES:
        raise BadInputError(f"--filter: unknown filter {args.filter!r} (known: {', '.join(FILTER_NAMES)})")
    params = read_params(args.params)
    model = get_model(params.model)
    filt = make_filter(params, args.filter, seed)
    log = read_insertion_log(args.log, model.n_segments)
    track = filt.run(log)
    write_track(args.out, track)
    if args.filter == "ekf" and log.directions is not None and np.isfinite(log.directions).any():
        # after the write: a bad --out must stay a one-line error
        print(f"needlenav estimate: {args.log}: the 5-DoF sensor axes are not used by --filter ekf "
              "(--filter ekf-gated uses them)", file=sys.stderr)
    return 0
