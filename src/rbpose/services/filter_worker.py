"""``rbpose filter-worker``: host particle-filter tracks and publish their poses."""

from __future__ import annotations

import argparse

from rbpose.common.bus import StopFlag, session
from rbpose.common.config import add_bus_arguments, bus_config_from_args, default_service_id, file_section


def parse_params(items: list[str]) -> dict:
    """``["likelihood_sigma=0.02", "motion_model=constant_velocity", "ok_margin=none"]`` -> typed dict (numbers
    where they parse; ``none`` / ``null`` is None, which turns off the parameters that take it: ``ok_margin``,
    ``ok_threshold``, ``search_threshold``, ``box_to_crop_ratio``, ``refine_ok_contour``)."""
    out: dict = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or not name:
            raise ValueError(f"--param expects NAME=VALUE, got {item!r}")
        if value.strip().lower() in ("none", "null"):
            out[name] = None
            continue
        try:
            out[name] = int(value)
        except ValueError:
            try:
                out[name] = float(value)
            except ValueError:
                out[name] = value
    return out


def checked_params(items: list[str]) -> dict:
    """``--param`` items parsed (:func:`parse_params`) and checked against the filter's parameters; raises
    ``ValueError`` naming the bad one (unknown, wrong type, out of range)."""
    from rbpose.filter_worker.params import FilterParams

    given = parse_params(items)
    FilterParams().override(**given)  # validated on construction
    return given


def budget_value(text: str) -> float | str:
    """``--budget``'s value: a fraction in (0, 4] of the camera period, or ``off``."""
    if text.strip().lower() in ("off", "none"):
        return "off"
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a fraction of the camera period or 'off', got {text!r}") from None
    if not (0.0 < v <= 4.0):
        raise argparse.ArgumentTypeError(f"budget fraction must be in (0, 4], got {text!r}")
    return v


def budget_arguments(budget: str | None, fps: float) -> list[str]:
    """The filter worker's ``--budget`` for an evaluation at ``fps``: the one given, else off in lockstep
    (``fps`` 0: every frame waits for its poses, so the round trip is no constraint and the figures must not
    depend on the machine's speed), else the filter's default (nothing passed)."""
    if budget is not None:
        return ["--budget", str(budget)]
    return ["--budget", "off"] if fps == 0 else []


def lockstep_arguments(fps: float) -> list[str]:
    """The filter worker's ``--lockstep`` for an evaluation at ``fps`` (0: lockstep, each frame waits for its
    poses), else nothing."""
    return ["--lockstep"] if fps == 0 else []


def _budget_fraction(given: float | str | None, section: dict) -> float | None:
    """The budget fraction from ``--budget`` (wins), else the config file's ``budget_fraction`` (``off``/null:
    off), else the default 0.8."""
    if given is None:
        given = section.get("budget_fraction", 0.8)
    if given is None or (isinstance(given, str) and given.lower() == "off"):
        return None
    return float(given)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_bus_arguments(parser)
    parser.add_argument("--id", dest="filter_id", help="filter id (default filter-<host>-<pid>)")
    parser.add_argument("--particles", type=int, help="particles per track (default 100)")
    parser.add_argument("--reply-timeout-ms", type=float, help="abandon a scoring reply after this (default 250)")
    parser.add_argument("--in-flight", type=int, choices=(1, 2), dest="max_in_flight",
                        help="tracking requests in flight per track (default 1; 2 plans the next frame before the "
                             "reply is in: for a GPU worker across a slow link, docs/algorithm.md §11.7)")
    parser.add_argument("--budget", type=budget_value, default=None, metavar="FRACTION|off",
                        help="adaptive compute budget: each track's scoring round trip aims at FRACTION of its "
                             "camera's period, with min_particles to n_particles particles (default 0.8; off: "
                             "always n_particles, as lockstep evaluation runs; docs/algorithm.md §16)")
    parser.add_argument("--seed", type=int, help="random seed (reproducible runs)")
    parser.add_argument("--lockstep", action="store_true",
                        help="the cameras publish each frame only once its poses are out (rbpose camera --lockstep): "
                             "a lost track's pose of a frame it searches goes out with the search's result, so a run "
                             "does not depend on how long the search took")
    parser.add_argument(
        "--param",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="filter parameter override for every track (repeatable), e.g. likelihood_sigma=0.02",
    )


def run(args: argparse.Namespace) -> int:
    from rbpose.filter_worker.params import FilterParams
    from rbpose.filter_worker.service import FilterOptions, FilterWorker

    section = file_section(args, "filter")
    params = FilterParams.from_dict(section.get("params"))
    if args.particles:
        params = params.override(n_particles=args.particles)
    if args.param:
        params = params.override(**parse_params(args.param))
    options = FilterOptions(
        filter_id=args.filter_id or section.get("id") or default_service_id("filter"),
        params=params,
        object_params=section.get("objects", {}),
        reply_timeout_ms=args.reply_timeout_ms or section.get("reply_timeout_ms", 250.0),
        max_in_flight=args.max_in_flight or section.get("max_in_flight", 1),
        budget_fraction=_budget_fraction(args.budget, section),
        seed=args.seed if args.seed is not None else section.get("seed"),
        lockstep=bool(args.lockstep or section.get("lockstep", False)),
    )
    stop = StopFlag()
    with session(bus_config_from_args(args, role="filter")) as s:
        print(f"rbpose filter-worker {options.filter_id} up", flush=True)
        FilterWorker(s, options).run(stop)
    return 0
