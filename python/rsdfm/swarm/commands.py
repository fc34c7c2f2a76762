"""`rsdfm swarm` (one process per UAV over Zenoh) and `rsdfm keygen` (the swarm's keys)."""

from __future__ import annotations

import argparse
from pathlib import Path

from rsdfm.commandline import add_live, add_out_dir, add_quiet, positive_int, say, write_json


def register(subparsers: argparse._SubParsersAction) -> None:
    swarm = subparsers.add_parser(
        "swarm",
        help="run a collaboration session as a swarm: one process per UAV over Zenoh, signed messages",
        description="Play a session (as `rsdfm demo` does) with one OS process per UAV and a recorder, all "
        "Zenoh peers on 127.0.0.1 only. Every message is signed and checked against the roster before it is "
        "decoded. Writes session.mcap (rsdfm replay / inspect read it), detections.json and report.json; "
        "swarm.json, while it runs, says where the processes listen.",
    )
    add_out_dir(swarm, "output directory")
    swarm.add_argument(
        "--config", default="demo", help="session config: a YAML path or a shipped name (demo)"
    )
    swarm.add_argument(
        "--uavs",
        type=positive_int,
        metavar="N",
        help="number of UAVs (default: one per camera of the session's dataset, as its tables name them)",
    )
    swarm.add_argument("--frames", type=positive_int, metavar="F", help="keyframes to play (the config's)")
    swarm.add_argument(
        "--keys",
        type=Path,
        metavar="DIR",
        help="the swarm's keys as `rsdfm keygen` writes them (default: fresh keys for this run only)",
    )
    swarm.add_argument(
        "--realtime",
        choices=("on", "off"),
        default="off",
        help="on: frames at their keyframe times, fusion at capture + the link's deadline; "
        "off (default): as fast as the swarm goes",
    )
    swarm.add_argument(
        "--transport",
        choices=("tcp", "tls"),
        default="tcp",
        help="tls: mutual TLS with the certificates of `rsdfm keygen` (a peer without one from the "
        "swarm's CA cannot connect, and nothing travels in the clear); tcp (default): plain TCP",
    )
    swarm.add_argument(
        "--max-message-bytes",
        type=positive_int,
        metavar="B",
        help="largest collaboration message a receiver reads (default: 4× the session's message); "
        "larger ones are refused unread",
    )
    swarm.add_argument(
        "--peer-timeout", type=float, default=60.0, metavar="S", help="longest wait for a live peer's message"
    )
    swarm.add_argument(
        "--chunk-bytes",
        type=positive_int,
        default=1 << 20,
        metavar="B",
        help="MCAP chunk size of the recording: a killed recorder loses at most one chunk (1 MiB)",
    )
    add_live(swarm)
    add_quiet(swarm)
    swarm.set_defaults(handler=run_swarm)

    keygen = subparsers.add_parser(
        "keygen",
        help="generate a swarm's Ed25519 keys and roster, and its TLS CA and certificates",
        description="Write DIR/uav_<id>.key (private, mode 0600) for UAVs 1..N and DIR/roster.json (their "
        "public keys), and for --transport tls the swarm's CA (DIR/ca.pem, DIR/ca.key) and a certificate "
        "per UAV and for the recorder (DIR/<uav_id|recorder>.pem and .tls.key). Existing files are never "
        "overwritten.",
    )
    add_out_dir(keygen, "key directory (created with mode 0700)")
    keygen.add_argument("--uavs", type=positive_int, required=True, metavar="N", help="number of UAVs")
    keygen.set_defaults(handler=run_keygen)


def run_swarm(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from rsdfm.session.config import load_session_config
    from rsdfm.swarm.config import DETECTIONS_JSON, REPORT_JSON, SwarmConfig
    from rsdfm.swarm.launcher import run_swarm as launch

    session = load_session_config(args.config)
    if args.frames is not None:
        session = session.replace(frames=args.frames)
    uavs = args.uavs if args.uavs is not None else len(dataset_cameras(session.data))
    swarm = SwarmConfig(
        uavs=uavs,
        realtime=args.realtime == "on",
        transport=args.transport,
        max_message_bytes=args.max_message_bytes,
        peer_timeout_s=args.peer_timeout,
        recorder_chunk_bytes=args.chunk_bytes,
        live_port=args.live,
    )
    if args.live is not None:
        say(args, f"live view   ws://127.0.0.1:{args.live}  (Foxglove → Open connection)")
    bar = tqdm(total=session.frames * uavs, desc="swarm", unit="frame", disable=args.quiet)

    def progress(done: int) -> None:
        if done > bar.n:
            bar.update(done - bar.n)

    try:
        report = launch(session, swarm, args.out, args.keys, write_json, progress)
    finally:
        bar.close()
    for uav, row in report["uavs"].items():
        if row["missing_from"] is not None:
            say(args, f"warning: UAV {uav} {row['ending']}, missing from frame {row['missing_from']}")
        refused = ", ".join(f"{count} {reason}" for reason, count in row["rejected"].items())
        if refused:
            say(args, f"UAV {uav} refused: {refused}")
    say(args, f"recording   {report['recorder']['recording']}")
    say(args, f"detections  {args.out / DETECTIONS_JSON}")
    say(args, f"report      {args.out / REPORT_JSON}")
    return 0


def run_keygen(args: argparse.Namespace) -> int:
    from rsdfm.codec import auth
    from rsdfm.swarm.config import SwarmConfig
    from rsdfm.swarm.keys import write_swarm_keys

    write_swarm_keys(args.out, SwarmConfig(uavs=args.uavs).uav_ids)
    say(args, f"keys        {args.out}/uav_<1..{args.uavs}>.key (private: keep them on their UAVs)")
    say(args, f"roster      {auth.roster_path(args.out)}")
    say(args, f"TLS         {args.out}/ca.pem, a certificate per member (ca.key: keep it where it is)")
    return 0


def dataset_cameras(data: str) -> tuple[str, ...]:
    """The camera channels of the dataset a session names (``UAV_1`` …): one UAV each."""
    from rsdfm.data.tables import NuScenesTables
    from rsdfm.files import resolve_path

    return NuScenesTables(resolve_path(data)).camera_channels()
