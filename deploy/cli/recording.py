"""``lcdm record``, ``lcdm replay``, ``lcdm verify`` and ``lcdm audit``: MCAP recordings of the
bus, re-published, re-cleared and audited."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from deploy.cli.bus import check_transport


def add_record(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    rc = sub.add_parser(
        "record",
        help="MCAP recordings: recover a cut file, export to JSON",
        description="recover IN OUT: rewrite a recording cut mid-write (e.g. a killed recorder) "
        "into an indexed MCAP file, keeping every complete chunk, and say how many messages were "
        "saved. export FILE --json OUT: the same recording with every payload decoded to JSON "
        "(message encoding json), for plotting DLMP, intensity and bids in Foxglove or Lichtblick.",
    )
    rsub = rc.add_subparsers(dest="action", required=True, metavar="ACTION")
    rv = rsub.add_parser("recover", help="rewrite a cut recording into an indexed one")
    rv.add_argument("file", type=Path, help="the cut recording (IN)")
    rv.add_argument("out", type=Path, help="the indexed recording to write (OUT)")
    ex = rsub.add_parser("export", help="the recording with payloads decoded to JSON")
    ex.add_argument("file", type=Path, help="a recording")
    ex.add_argument("--json", dest="out", type=Path, required=True, help="OUT.mcap to write")
    rc.set_defaults(func=cmd_record)


def cmd_record(args: argparse.Namespace) -> int:
    from deploy.recording.format import export_json, recover

    src, dst = Path(args.file), Path(args.out)
    if src.resolve() == dst.resolve():
        raise ValueError(f"{dst}: the output must be another file than the input")
    if args.action == "recover":
        n = recover(src, dst)
        print(f"{dst}: {n} messages saved (indexed)")
    else:
        n = export_json(src, dst)
        print(f"{dst}: {n} messages as JSON")
    return 0


def add_replay(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    from dso_service.opf_paths import OPF_PATHS

    pl = sub.add_parser(
        "replay",
        help="re-publish a recording through a router with its recorded timing",
        description="Re-publish the messages of a recording, byte for byte and in order, with "
        "their recorded timing (like ros2 bag play), through the router at --connect or through "
        "a router of its own (its client configs go to --run-dir, so a fresh DSO or agent can "
        "join). Liveliness tokens are replayed too. The replay has its own access-control role: "
        "it may publish only under the run id it replays to. With --into dso it starts a router "
        "and a fresh DSO itself, plays the recorded agents' side (bids, Ready, tokens) into it "
        "in answer to its Signals, and reports per hour how the new clearing differs from the "
        "recorded one (0 for the recorded scenario; a what-if with --scenario FILE or --set); "
        "--record OUT.mcap records the replayed run, for lcdm view FILE --compare OUT.mcap.",
    )
    pl.add_argument("file", type=Path, help="the recording")
    pl.add_argument(
        "--rate", type=float, default=1.0, help="time scale (default 1; 2 = twice as fast)"
    )
    pl.add_argument("--max", action="store_true", help="as fast as possible, order kept")
    pl.add_argument(
        "--keys",
        action="append",
        metavar="KEYEXPR",
        help="only keys matching this key expression under the run, e.g. 'agent/*/bid', "
        "'alive/agent/*', 'dso/**' (repeatable; default everything)",
    )
    pl.add_argument(
        "--start-offset",
        type=float,
        default=0.0,
        metavar="S",
        help="skip the first S seconds of the recording",
    )
    pl.add_argument("--loop", action="store_true", help="play again and again until stopped")
    pl.add_argument(
        "--run",
        default=None,
        metavar="NEW",
        help="publish under run id NEW (keys and the payloads' run field)",
    )
    pl.add_argument(
        "--connect",
        default=None,
        metavar="ENDPOINT",
        help="a running router (tcp/HOST:PORT or tls/HOST:PORT, the transport of its configs); "
        "needs --run-dir of its configs (DIR/zenoh/replay.json5: a run directory, or the "
        "replay folder of lcdm sites plan)",
    )
    pl.add_argument(
        "--transport",
        default=None,
        choices=["tcp", "tls"],
        help="for its own router and --into dso: tcp (default) or tls (mutual TLS on every "
        "link, a certificate per process from a CA made for the replay)",
    )
    pl.add_argument(
        "--run-dir",
        type=Path,
        default=None,
        help="the router's run directory (default runs/replay-<time> for its own)",
    )
    pl.add_argument(
        "--scenario",
        default=None,
        help="for its own router and --into dso: the scenario, name or .toml (default: the "
        "recording's); a changed one is a what-if",
    )
    pl.add_argument(
        "--into",
        choices=["dso"],
        default=None,
        help="dso: start a router and a fresh DSO, play the agents' side into it, compare",
    )
    pl.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="--into dso: a what-if change to the DSO's grid (repeatable): v_min_pu, v_max_pu, "
        "p_grid_max_mw, voll_usd_per_mwh, gen_kind.<kind>.<a|b|c|ef>, res_kind.<kind>.<cost|ef>",
    )
    pl.add_argument(
        "--seed",
        type=int,
        default=None,
        help="--into dso: the recorded run's seed (default: the recording's metadata)",
    )
    pl.add_argument(
        "--opf",
        default=None,
        choices=list(OPF_PATHS),
        help="--into dso: the fresh DSO's OPF path (default fast); the path the recorded DSO "
        "cleared on (lcdm up --opf) re-clears it exactly, the other within their agreement",
    )
    pl.add_argument(
        "--json",
        type=Path,
        default=None,
        help="--into dso: write the report here (default RUN_DIR/replay_diff.json)",
    )
    pl.add_argument(
        "--record",
        type=Path,
        default=None,
        metavar="OUT.mcap",
        help="--into dso: record the replayed run (the bids played, everything the new DSO "
        "published) into OUT.mcap, to see it beside the recording: lcdm view FILE --compare "
        "OUT.mcap",
    )
    pl.add_argument(
        "--wait",
        type=float,
        default=5.0,
        metavar="S",
        help="wait up to S seconds for subscribers before starting (default 5)",
    )
    pl.add_argument("--log", type=Path, default=None, help="JSON-lines log file")
    pl.set_defaults(func=cmd_replay)


def cmd_replay(args: argparse.Namespace) -> int:
    import tempfile

    from bus_schema.files import atomic_write_text
    from bus_schema.jsonlog import setup_logging
    from bus_schema.session import Bus
    from deploy.bus.router import config_transport, rooted, start_router_process
    from deploy.recording.format import RecordingReader
    from deploy.recording.replay import ReplayOptions, replay
    from deploy.scenario.model import load_scenario
    from deploy.scenario.processes import speakers

    check_transport(args)
    if args.into == "dso":
        return _replay_into_dso(args)
    for flag, given in (("--set", args.set), ("--seed", args.seed), ("--json", args.json),
                        ("--record", args.record), ("--opf", args.opf)):  # fmt: skip
        if given:
            raise ValueError(f"{flag}: only with --into dso")
    opts = ReplayOptions(
        rate=args.rate,
        max_speed=args.max,
        keys=args.keys or [],
        start_offset_s=args.start_offset,
        loop=args.loop,
        run=args.run,
        wait_s=args.wait,
    )
    meta = RecordingReader(args.file).read_meta()
    target = args.run or meta.run
    logger = setup_logging("replay", args.log)
    router = None
    with tempfile.TemporaryDirectory() as tmp:
        if args.connect is not None:
            if args.run_dir is None:
                raise ValueError("--connect needs --run-dir: the router's DIR/zenoh/replay.json5")
            own = Path(args.run_dir) / "zenoh" / "replay.json5"
            if not own.exists():
                raise ValueError(
                    f"--run-dir {args.run_dir}: no zenoh/replay.json5 (start the "
                    "router with a replay role: lcdm router --replay-run RUN)"
                )
            if args.transport is not None:
                raise ValueError("--transport: not with --connect (its endpoint says it)")
            cfg = rooted(json.loads(own.read_text()), Path(args.run_dir))
            wanted, given = config_transport(cfg), args.connect.partition("/")[0]
            if given != wanted:
                raise ValueError(
                    f"--connect {args.connect}: {own} is a {wanted} client config; connect "
                    f"with {wanted}/HOST:PORT"
                )
            cfg["connect"]["endpoints"] = [args.connect]
            config = Path(tmp) / "replay.json5"
            atomic_write_text(config, json.dumps(cfg), mode=0o600)
        else:
            scn = load_scenario(args.scenario or meta.scenario or "ieee33")
            run_dir = Path(
                args.run_dir or Path("runs") / f"replay-{time.strftime('%Y%m%d-%H%M%S')}"
            )
            router, _ = start_router_process(
                scn.agent_ids,
                scn.edges,
                run_dir,
                speakers=speakers(scn.agent_ids, meta.algo or None),
                run=target,
                replay_run=target,
                transport=args.transport or "tcp",
            )
            config = run_dir / "zenoh" / "replay.json5"
        try:
            with Bus(config) as bus:
                n = replay(
                    args.file,
                    bus.session,
                    opts,
                    logger,
                    lambda m: print(m, file=sys.stderr, flush=True),
                )
        finally:
            if router is not None:
                router.terminate()
                router.wait(20)
    print(f"replayed {n} messages under run {target}", file=sys.stderr)
    return 0


def _replay_into_dso(args: argparse.Namespace) -> int:
    """``lcdm replay FILE --into dso``: the report as JSON and a short table; exit 1 if the
    DSO failed or left the recorded protocol."""
    from bus_schema.files import atomic_write_text
    from deploy.experiments.replay_dso import REPORT_FILE, replay_into_dso
    from deploy.recording.follow import FollowOptions
    from deploy.run.spec import parse_settings
    from dso_service.grid_changes import GridChanges

    for flag, given in (("--keys", args.keys), ("--start-offset", args.start_offset),
                        ("--loop", args.loop), ("--connect", args.connect)):  # fmt: skip
        if given:
            raise ValueError(f"{flag}: not with --into dso (it plays the whole agents' side)")
    if args.rate != 1.0 and args.max:
        raise ValueError("--rate and --max: give one")
    changes = GridChanges.from_settings(parse_settings(args.set))
    run_dir = Path(args.run_dir or Path("runs") / f"replay-{time.strftime('%Y%m%d-%H%M%S')}")
    diff = replay_into_dso(
        Path(args.file),
        run_dir,
        FollowOptions(rate=args.rate, max_speed=args.max, run=args.run),
        args.scenario,
        changes,
        args.seed,
        lambda m: print(m, file=sys.stderr, flush=True),
        args.record,
        args.transport or "tcp",
        args.opf or "fast",
    )
    out = args.json or run_dir / REPORT_FILE
    atomic_write_text(out, diff.model_dump_json(indent=1))
    units = {"dlmp": "$/MWh", "ci": "t/MWh", "demand": "MW", "shed": "MW", "v_min": "p.u."}
    print(f"{'quantity':<8} {'unit':>6} {'max abs':>10} {'max rel':>9} {'hours differing':>16}")
    for q, w in diff.worst.items():
        print(f"{q:<8} {units[q]:>6} {w.abs:10.3g} {w.rel:9.2e} {w.hours_differing:>10d} / "
              f"{len(diff.hours)}")  # fmt: skip
    worst = sorted((h for h in diff.hours if not h.zero), key=lambda h: -h.dlmp.rel)[:8]
    if worst:
        print(f"{'episode':>7} {'att':>3} {'hour':>4} {'DLMP rel':>9} {'CI rel':>9} "
              f"{'v_min abs':>9} {'demand MW':>9}  (largest DLMP differences)")  # fmt: skip
        for h in worst:
            print(f"{h.episode:7d} {h.attempt:3d} {h.t:4d} {h.dlmp.rel:9.2e} {h.ci.rel:9.2e} "
                  f"{h.v_min.abs:9.2e} {h.demand.abs:9.2e}")  # fmt: skip
    verdict = "identical to the recording" if diff.zero else "differs from the recording"
    print(
        f"{len(diff.hours)} hours of {diff.episodes} episodes re-cleared by a fresh DSO in "
        f"{diff.wall_s:.1f} s ({len(diff.missing_hours)} recorded hours not cleared, "
        f"{len(diff.verdicts_differ)} verdicts differ): {verdict}; report {out}"
    )
    if args.record is not None:
        print(f"recorded the replayed run in {args.record}: lcdm view {args.file} --compare "
              f"{args.record}")  # fmt: skip
    if diff.dso_exit != 0:
        print(f"error: the DSO exited with {diff.dso_exit} (its log: {run_dir}/logs)")
        return 1
    return 0


def add_verify(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    from dso_service.opf_paths import OPF_PATHS

    vf = sub.add_parser(
        "verify",
        help="re-clear every recorded hour and compare with the published prices",
        description="Re-clear every hour of a recording from its recorded bids with the DSO's "
        "own bid book (the imputation of missing bids) and clearing function, and report the "
        "largest difference of DLMP and carbon intensity from the recorded signals, per hour and "
        "overall. Exit code 1 past --tolerance (relative). It needs the DSO's private data "
        "(network, background load, renewable output, prices: the dso_service package), so it is "
        "run by whoever holds the DSO's data: the DSO itself or its regulator.",
    )
    vf.add_argument("file", type=Path, help="the recording")
    vf.add_argument("--scenario", required=True, help="the run's scenario (name or .toml)")
    vf.add_argument(
        "--tolerance", type=float, default=1e-6, help="largest relative difference (1e-6)"
    )
    vf.add_argument(
        "--opf",
        default="fast",
        choices=list(OPF_PATHS),
        help="the OPF path the DSO cleared on (lcdm up --opf; default fast)",
    )
    vf.add_argument("--json", type=Path, default=None, help="also write the report here")
    vf.set_defaults(func=cmd_verify)


def cmd_verify(args: argparse.Namespace) -> int:
    from bus_schema.files import atomic_write_text
    from deploy.recording.verify import verify

    report = verify(
        Path(args.file),
        args.scenario,
        args.tolerance,
        lambda m: print(m, file=sys.stderr, flush=True),
        args.opf,
    )
    if args.json is not None:
        atomic_write_text(args.json, report.model_dump_json(indent=1))
    print(f"{'episode':>7} {'hour':>4} {'DLMP rel':>9} {'CI rel':>9} {'demand MW':>9}")
    for h in report.hours:
        print(f"{h.episode:7d} {h.t:4d} {h.dlmp_rel:9.1e} {h.ci_rel:9.1e} {h.demand_abs_mw:9.1e}")
    verdict = "ok" if report.ok else "FAILED"
    print(
        f"{len(report.hours)} hours re-cleared ({report.unmatched_hours} without their next "
        f"signal): worst DLMP {report.worst_dlmp_rel:.2e}, worst carbon intensity "
        f"{report.worst_ci_rel:.2e} relative (tolerance {report.tolerance:g}): {verdict}"
    )
    return 0 if report.ok else 1


def add_audit(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    au = sub.add_parser(
        "audit",
        help="per-sender traffic of a recording; fails on ACL, critic or privacy violations",
        description="Per sender: the keys, message types, counts, bytes and rates of a "
        "recording. Fails (exit 1) if a message is on a key no process of the run may publish "
        "under (by the run's generated access control, DIR/zenoh/router.json5), if a critic "
        "comes from anything but an agent, or if any private value of an agent (utility "
        "coefficients, allowance, load parameters, meter series, episode reward and cost) "
        "appears in any payload as the encoded number itself (msgpack float64/float32, numpy "
        "array bytes). Needs the run directory's private files: run it where the run was made.",
    )
    au.add_argument("file", type=Path, help="the recording")
    au.add_argument("--run-dir", required=True, type=Path, help="the run directory")
    au.add_argument("--json", type=Path, default=None, help="also write the report here")
    au.add_argument("--show", type=int, default=20, help="violations to print (default 20)")
    au.set_defaults(func=cmd_audit)


def cmd_audit(args: argparse.Namespace) -> int:
    from bus_schema.files import atomic_write_text
    from deploy.recording.audit import audit

    report = audit(Path(args.file), Path(args.run_dir))
    if args.json is not None:
        atomic_write_text(args.json, report.model_dump_json(indent=1))
    print(f"run {report.run}: {report.duration_s:.1f} s of traffic")
    print(f"{'sender':<16} {'messages':>8} {'msg/s':>8} {'bytes':>11} {'B/s':>9}  keys / types")
    for name, st in report.senders.items():
        print(
            f"{name:<16} {st.messages:8d} {st.messages_per_s:8.2f} {st.bytes:11d} "
            f"{st.bytes_per_s:9.0f}  {len(st.keys)} keys: {', '.join(st.keys[:4])}"
            f"{' ...' if len(st.keys) > 4 else ''}"
        )
        print(f"{'':<16} {'':>8}  types: {st.types}")
    for v in report.violations[: args.show]:
        print(f"VIOLATION {v}")
    if len(report.violations) > args.show:
        print(f"... and {len(report.violations) - args.show} more violations")
    print(f"audit: {'ok' if report.ok else f'FAILED ({len(report.violations)} violations)'}")
    return 0 if report.ok else 1


def add_parsers(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    add_record(sub)
    add_replay(sub)
    add_verify(sub)
    add_audit(sub)
