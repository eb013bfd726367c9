"""``lcdm view``: a local web page of the feeder, following a deployment or playing a recording."""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from pathlib import Path


def add_view(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    vw = sub.add_parser(
        "view",
        help="a web page of the feeder, live from a deployment's bus or from a recording",
        description="Serve a local web page (default http://127.0.0.1:8765/) that shows the "
        "feeder's one-line diagram with every bus coloured by voltage, DLMP or carbon intensity "
        "(the DSO's per-bus results; the agents' buses marked), "
        "the episode and hour, each agent's cleared load and its emission so far against its "
        "allowance, and the team's emission and return per episode. --run-dir DIR follows a "
        "running deployment over its bus as the read-only 'view' role (it hears the DSO's "
        "signals and clearings, never a bid or a critic) and keeps going through restarts and "
        "after the run ends; FILE.mcap plays a recording with its recorded timing, with pause, "
        "seek and speed on the page; --compare B.mcap shows a second recording of the same "
        "episodes beside it at the same hour (the what-if of lcdm replay FILE --into dso --set "
        "... --record B.mcap). --zenoh-config FILE --run RUN --network NET --agents IDS "
        "follows a run through a router elsewhere (the view folder of lcdm sites plan: no run "
        "directory, no allowances). The page needs no network: Plotly is served from the "
        "installed plotly package (pip install -c constraints.txt '.[view]').",
    )
    vw.add_argument("file", nargs="?", type=Path, default=None, help="a recording (FILE.mcap)")
    vw.add_argument(
        "--run-dir",
        type=Path,
        default=None,
        help="the deployment's run directory (live); with FILE, where the agents' metrics "
        "(the team's return) are read from",
    )
    vw.add_argument(
        "--scenario",
        default=None,
        help="with FILE: the run's scenario (name or .toml; default the recording's)",
    )
    vw.add_argument(
        "--compare",
        type=Path,
        default=None,
        metavar="B.mcap",
        help="with FILE: a second recording of the same scenario shown beside FILE at the same "
        "episode, attempt and hour (e.g. lcdm replay FILE --into dso --set v_min_pu=0.95 "
        "--record B.mcap)",
    )
    vw.add_argument(
        "--zenoh-config",
        type=Path,
        default=None,
        help="live through a router elsewhere: the view role's client config (with --run, "
        "--network, --agents)",
    )
    vw.add_argument("--run", default=None, help="with --zenoh-config: the run id to follow")
    vw.add_argument(
        "--network", default=None, help="with --zenoh-config: the built-in network, e.g. ieee33"
    )
    vw.add_argument(
        "--agents", nargs="+", default=None, help="with --zenoh-config: the agents' ids (buses)"
    )
    vw.add_argument("--host", default="127.0.0.1", help="address to serve on (127.0.0.1)")
    vw.add_argument("--port", type=int, default=8765, help="port (8765; 0: any free port)")
    vw.set_defaults(func=cmd_view)


def cmd_view(args: argparse.Namespace) -> int:
    from deploy.view.server import Hub, serve  # the standard library only: serve at once

    remote = [args.run, args.network, args.agents]
    if args.zenoh_config is not None:
        if args.file is not None or args.run_dir is not None:
            raise ValueError("--zenoh-config: not with FILE or --run-dir (one source)")
        if None in remote:
            raise ValueError("--zenoh-config: needs --run, --network and --agents")
        if not Path(args.zenoh_config).is_file():
            raise FileNotFoundError(f"--zenoh-config {args.zenoh_config}: no such file")
    elif any(v is not None for v in remote):
        raise ValueError("--run, --network, --agents: only with --zenoh-config")
    elif args.file is None and args.run_dir is None:
        raise ValueError(
            "view: give a recording FILE.mcap, --run-dir DIR of a deployment or --zenoh-config"
        )
    for path in (args.file, args.compare):
        if path is not None and not Path(path).is_file():
            raise FileNotFoundError(f"{path}: no such recording")
    if args.compare is not None and args.file is None:
        raise ValueError("--compare: needs a recording FILE.mcap to compare with")
    if not 0 <= args.port <= 65535:
        raise ValueError(f"--port: {args.port} is not a port number")
    hub = Hub()
    try:
        server = serve(hub, args.host, args.port)
    except OSError as err:
        raise ValueError(
            f"--host/--port: cannot serve on {args.host}:{args.port} ({err})"
        ) from None
    host, port = server.server_address[:2]
    print(f"lcdm view: http://{host}:{port}/", flush=True)
    stop = threading.Event()
    for s in (signal.SIGTERM, signal.SIGINT):
        signal.signal(s, lambda *_: stop.set())
    try:
        if args.file is not None:
            _play(args, hub, stop)
        else:
            _follow(args, hub, stop)
    finally:
        hub.close()
        server.shutdown()
        server.server_close()
    return 0


def _play(args: argparse.Namespace, hub: object, stop: threading.Event) -> None:
    from deploy.recording.format import RecordingReader
    from deploy.run.metrics import episode_totals
    from deploy.scenario.model import load_scenario
    from deploy.view.playback import Player, Source, dso_samples

    meta = RecordingReader(args.file).read_meta()
    scenario = args.scenario or meta.scenario
    if not scenario:
        raise ValueError(f"{args.file}: the recording names no scenario: give --scenario")
    metrics = Path(args.run_dir) / "metrics" if args.run_dir is not None else None

    def returns() -> dict[int, float]:
        if metrics is None:
            return {}
        return {int(t["episode"]): float(t["return"]) for t in episode_totals(metrics)}

    scn = load_scenario(scenario)
    samples = dso_samples(args.file, meta.run)
    print(f"lcdm view: {len(samples)} DSO samples of run {meta.run}", file=sys.stderr, flush=True)
    beside = None
    if args.compare is not None:
        other = RecordingReader(args.compare).read_meta()
        if other.scenario != meta.scenario and not args.scenario:
            raise ValueError(
                f"--compare: {args.compare} is of scenario {other.scenario!r}, {args.file} of "
                f"{meta.scenario!r}: give the --scenario both are drawn on"
            )
        theirs = dso_samples(args.compare, other.run)
        beside = Source(theirs, other.run, Path(args.compare).name)
    label = Path(args.file).name if beside is not None else None
    Player(samples, meta.run, scn, hub, stop, returns, label, beside).run()  # type: ignore[arg-type]


def _follow(args: argparse.Namespace, hub: object, stop: threading.Event) -> None:
    from bus_schema.jsonlog import setup_logging
    from deploy.view.live import Follower, Remote

    source: Path | Remote = (
        Path(args.run_dir)
        if args.run_dir is not None
        else Remote(Path(args.zenoh_config), args.run, args.network, args.agents)
    )
    Follower(source, hub, stop, setup_logging("view", None)).run()  # type: ignore[arg-type]
