"""The live system: `topside worker`, `hub`, `console`, `check`, `drone` and `keys`."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from console.cli.common import command, emit, port_number, positive
from db.errors import TopsideError
from db.site import SITE_ENV


def register(sub: argparse._SubParsersAction) -> None:
    command(
        sub,
        "worker",
        "measure one camera live and publish over ZeroMQ",
        worker_arguments,
        cmd_worker,
    )
    command(
        sub,
        "hub",
        "subscribe to every worker, track the cones, record, republish for consoles",
        hub_arguments,
        cmd_hub,
        store=True,
    )
    command(
        sub,
        "console",
        "the operator's screen: four cones, heading, camera health, alarms, session",
        console_arguments,
        cmd_console,
    )
    command(
        sub,
        "check",
        "pre-installation readiness: GO or NO-GO per cone, with the reasons",
        check_arguments,
        cmd_check,
    )
    command(
        sub,
        "drone",
        "put a drone camera on station (its endurance timer starts) or take it off",
        drone_arguments,
        cmd_drone,
    )
    command(
        sub,
        "keys",
        "make CURVE keys: the hub's, one pair per worker camera and per operator",
        keys_arguments,
        cmd_keys,
    )


def add_hub(p: argparse.ArgumentParser, help_: str = "the hub's publish endpoint") -> None:
    """--hub ENDPOINT, the hub's publish socket (default this box's)."""
    from worker.protocol import DEFAULT_HUB

    p.add_argument("--hub", default=DEFAULT_HUB, metavar="ENDPOINT", help=help_)


def worker_arguments(p: argparse.ArgumentParser) -> None:
    from worker.run import add_arguments

    p.description = (
        "One process per camera (systemd: topside-worker@CAMERA.service): opens the camera's "
        "source (/dev/videoN or usb:N, an HDMI capture device, file:PATH, rtsp://, rtmp://, "
        "http(s)://, sim://SCENARIO), timestamps every frame at capture, measures every pair it "
        "sees and publishes the measurements and a 1 Hz heartbeat (docs/protocol.md). A source "
        "that fails is retried with back-off; the worker itself keeps running."
    )
    add_arguments(p)


def cmd_worker(args: argparse.Namespace) -> int:
    from worker.run import main as worker_main

    return worker_main(args)


def hub_arguments(p: argparse.ArgumentParser) -> None:
    from worker.protocol import DEFAULT_HUB

    p.description = (
        "The headless hub (systemd: topside-hub.service): subscribes to the workers of the site "
        "(each camera's endpoint, docs/protocol.md), tracks the cones, records the session into "
        "the store and republishes the state for consoles, the last value of every topic kept "
        "for those that join late. One hub per store (a second is refused, naming the first). "
        "An open session of the site is resumed (a hub killed -9 leaves it open); SIGTERM, "
        "Ctrl-C or --seconds write what it holds and end the session."
    )
    p.add_argument("--site", help=f"site file (default ${SITE_ENV})")
    p.add_argument(
        "--publish",
        default=DEFAULT_HUB,
        help="where consoles subscribe (default %(default)s)",
    )
    p.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help="a worker endpoint to subscribe to (repeatable; default: every camera of the site)",
    )
    p.add_argument(
        "--bind",
        action="append",
        metavar="ENDPOINT",
        help="also bind a subscriber here for workers that connect (worker --connect)",
    )
    p.add_argument(
        "--control",
        metavar="ENDPOINT",
        help="where consoles acknowledge and shelve alarms (default: the publish port + 1; "
        "'none' for no control socket)",
    )
    p.add_argument("--new-session", action="store_true", help="start a new session")
    p.add_argument(
        "--latency-ms",
        type=positive,
        default=50.0,
        help="at most how long to wait past a capture time for the other cameras' frames of "
        "it; an epoch every live camera is past goes at once (default 50; raise it for a "
        "drone's radio link)",
    )
    p.add_argument(
        "--keys",
        type=Path,
        metavar="DIR",
        help="CURVE: accept only the worker keys listed in DIR/authorized/, encrypted "
        "(topside keys makes DIR; default: plain, for workers on this box)",
    )
    p.add_argument(
        "--datagram-port",
        type=port_number,
        default=0,
        metavar="PORT",
        help="the UDP port for the measurements of cameras with datagrams = true in the site "
        "file (a drone's radio link; only with --keys), on each address of this host that faces "
        "one; default 0: one the system picks, said in the hub's log; the workers must reach it",
    )
    p.add_argument("--seconds", type=positive, help="stop after this long (tests, demos)")
    p.add_argument(
        "--log-level",
        default="INFO",
        choices=["DEBUG", "INFO", "WARNING", "ERROR"],
        type=str.upper,
        help="the least a line on stderr says (default %(default)s)",
    )


def _load_site(args: argparse.Namespace, check_files: bool = True):
    """The site file of --site, else $TOPSIDE_SITE; problems as one block, then what to do."""
    import os

    from db.sitefile import SiteError, parse_site

    path = args.site or os.environ.get(SITE_ENV)
    if not path:
        raise TopsideError(f"name the site file with --site FILE or ${SITE_ENV}")
    try:
        return parse_site(path, check_files=check_files)
    except SiteError as exc:
        raise TopsideError(
            f"{exc}\nfix the site file and start again (`topside site check`)"
        ) from None


def cmd_hub(args: argparse.Namespace) -> int:
    from console.hub.service import run_hub
    from worker.security import KeysError

    site = _load_site(args, check_files=False)  # the calibrations are the workers' business
    try:
        return run_hub(
            site,
            args.db,
            publish=args.publish,
            connect=args.connect,
            bind=args.bind,
            new_session=args.new_session,
            seconds=args.seconds,
            latency_s=args.latency_ms / 1000.0,
            control=None if args.control == "none" else (args.control or ""),
            keys=args.keys,
            datagram_port=args.datagram_port,
            log_level=args.log_level,
        )
    except KeysError as exc:
        raise TopsideError(f"{exc}; --keys DIR") from None


def console_arguments(p: argparse.ArgumentParser) -> None:
    p.description = (
        "The Textual console: subscribes to the hub and shows the four cones' bullseyes (green "
        "zone the cone's largest diameter, tracker its smallest), the vertical clearance, heading "
        "and tilt, each camera's health, the alarms and the session, and the selected camera's "
        "annotated snapshot. Keyboard only; the keys are in the footer. Quitting it never stops "
        "the recording (the hub records on its own). Reads on a monochrome terminal and with "
        "NO_COLOR."
    )
    add_hub(p, "the hub's publish endpoint (default %(default)s)")
    p.add_argument(
        "--web",
        type=int,
        metavar="PORT",
        help="serve the console to a browser on this port instead (textual-serve)",
    )
    p.add_argument(
        "--host",
        default="127.0.0.1",
        help="with --web: the address to serve on (default 127.0.0.1, this box only)",
    )
    p.add_argument(
        "--open",
        action="store_true",
        help="with --web: allow a --host other than this box; a token is then required (one is "
        "made and printed at start, or --token-file)",
    )
    p.add_argument(
        "--token-file",
        type=Path,
        metavar="FILE",
        help="with --web --open: the token browsers must give, from this file's first line",
    )
    p.add_argument("--served", action="store_true", help=argparse.SUPPRESS)  # by textual-serve
    p.add_argument(
        "--export-dir",
        type=Path,
        default=Path("exports"),
        help="where the export key writes (default ./exports)",
    )


def cmd_console(args: argparse.Namespace) -> int:
    if args.web is not None:
        if args.host not in ("127.0.0.1", "localhost", "::1") and not args.open:
            raise TopsideError(
                f"--host {args.host} serves the console beyond this box: add --open to mean it"
            )
        from console.tui.web import LOCAL_HOSTS, new_token, read_token, serve_web

        token = None
        if args.token_file is not None:
            token = read_token(args.token_file)
        elif args.host not in LOCAL_HOSTS:
            token = new_token()
        return serve_web(args.hub, args.web, args.host, token)
    if not args.served and not sys.stdout.isatty():
        raise TopsideError(
            "the console needs a terminal (or serve it to a browser with --web PORT)"
        )
    from console.tui.app import run_console

    return run_console(args.hub, args.export_dir)


def check_arguments(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Listens to the hub for a few seconds and checks every camera (source live at 10 Hz or "
        "more, calibration present, matching the frames and younger than six months, every "
        "expected marker in view and no unknown one, marker sizes and estimated accuracy at the "
        "current range) and every pair, then says GO or NO-GO per cone with the reasons. Exits "
        "0 when every cone is GO, 1 otherwise."
    )
    add_hub(p, "the hub's publish endpoint (default %(default)s)")
    p.add_argument("--seconds", type=positive, default=3.0, help="how long to listen (default 3)")


def cmd_check(args: argparse.Namespace) -> int:
    from console.tui.client import HubClient
    from console.tui.readiness import format_readiness, readiness_of

    client = HubClient(args.hub).start()
    try:
        deadline = time.monotonic() + args.seconds
        while time.monotonic() < deadline:
            time.sleep(0.1)
    finally:
        client.stop()
    result = readiness_of(client.state, time.time())
    if result is None:
        raise TopsideError(
            f"nothing from the hub at {args.hub} in {args.seconds:g} s: start it "
            "(systemctl start topside-hub) or name it with --hub"
        )
    emit(args, result.to_json(), format_readiness(result))
    return 0 if result.go else 1


def drone_arguments(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Tells the hub that the drone carrying CAMERA is on station: its endurance timer counts "
        "down the camera's flight_min (site file), the hub says 'relieve drone' at the flight "
        "plan's relief time and 'LAND NOW' with less than 10 minutes left. off-station stops it."
    )
    p.add_argument("action", choices=("on-station", "off-station"))
    p.add_argument("camera", help="the drone's camera id (site file)")
    add_hub(p, "the hub's publish endpoint; its control socket is the next port")
    p.add_argument("--control", metavar="ENDPOINT", help="the hub's control socket itself")


def cmd_drone(args: argparse.Namespace) -> int:
    import getpass
    import socket

    from console.hub.service import control_for
    from console.tui.client import request

    endpoint = args.control or control_for(args.hub)
    if endpoint is None:
        raise TopsideError(f"--hub {args.hub}: not tcp://HOST:PORT; name the socket with --control")
    op = args.action.replace("-", "_")
    operator = f"{getpass.getuser()}@{socket.gethostname()}"
    reply = request(endpoint, {"op": op, "camera": args.camera, "operator": operator})
    if not reply.get("ok"):
        raise TopsideError(str(reply.get("text", "refused")))
    emit(args, reply, str(reply.get("text")))
    return 0


def keys_arguments(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Makes the hub's key pair (kept if it exists) and a pair for each --camera, and lists "
        "each worker's public key in OUT/authorized/, the keys the hub lets in (topside hub "
        "--keys OUT). A worker's host needs hub.key and its own .key_secret only. Secrets are "
        "written 0600; a key is never overwritten. --operator NAME makes an operator's pair "
        "(OUT/consoles/NAME.key_secret, its public key in OUT/operators/): with hub --keys, "
        "only these acknowledge and shelve alarms, named in the alarm log by the key's name. "
        "Copy NAME.key_secret and hub.key to the console's host as "
        "~/.config/topside/operator.key_secret and ~/.config/topside/hub.key (or name the "
        "secret with $TOPSIDE_OPERATOR_KEY, hub.key beside it)."
    )
    p.add_argument("--out", type=Path, required=True, help="the key folder")
    p.add_argument(
        "--camera", action="append", default=[], metavar="ID", help="a worker camera (repeatable)"
    )
    p.add_argument(
        "--operator",
        action="append",
        default=[],
        metavar="NAME",
        help="an operator allowed to acknowledge and shelve (repeatable)",
    )


def cmd_keys(args: argparse.Namespace) -> int:
    from worker.security import make_keys, make_operator_keys

    made = make_keys(args.out, args.camera) if args.camera or not args.operator else []
    made += make_operator_keys(args.out, args.operator) if args.operator else []
    lines = [f"wrote {len(made)} key files into {args.out}"]
    lines.append(
        f"  hub host: {args.out}/hub.key, hub.key_secret and authorized/ (topside hub --keys)"
    )
    for cam in args.camera:
        lines.append(
            f"  {cam}'s host: copy {args.out}/hub.key and workers/{cam}.key_secret "
            "(topside worker --keys)"
        )
    for name in args.operator:
        lines.append(
            f"  {name}'s console: copy {args.out}/consoles/{name}.key_secret and {args.out}/"
            "hub.key to ~/.config/topside/ as operator.key_secret and hub.key"
        )
    emit(args, {"files": [str(p) for p in made]}, "\n".join(lines))
    return 0
