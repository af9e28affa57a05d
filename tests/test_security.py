"""CURVE: a worker with a listed key reaches the hub's subscriber; one with an unlisted key, or
without CURVE, is refused at the handshake; key files are private; `topside keys` makes them."""

import re
import socket
import stat
import time
from pathlib import Path

import pytest
import zmq

from tests.cli import topside
from worker.security import HubAuth, KeysError, make_keys, secure_worker


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def publisher(ctx, keys, camera):
    pub = ctx.socket(zmq.PUB)
    pub.setsockopt(zmq.LINGER, 0)
    if keys is not None:
        secure_worker(pub, keys, camera)
    port = free_port()
    pub.bind(f"tcp://127.0.0.1:{port}")
    return pub, f"tcp://127.0.0.1:{port}"


def received(ctx, auth, endpoint, pub, seconds=2.0) -> int:
    sub = ctx.socket(zmq.SUB)
    sub.setsockopt(zmq.LINGER, 0)
    auth.secure(sub)
    sub.setsockopt(zmq.SUBSCRIBE, b"")
    sub.connect(endpoint)
    n = 0
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        pub.send_multipart([b"meas.x", b"hello"])
        if sub.poll(50):
            sub.recv_multipart()
            n += 1
    sub.close(0)
    return n


def test_only_listed_workers_get_through(tmp_path):
    keys = tmp_path / "keys"
    make_keys(keys, ["stern-a"])
    stranger = tmp_path / "stranger"
    make_keys(stranger, ["stern-a"])  # a valid pair, but not the one the hub lists
    ctx = zmq.Context()
    auth = HubAuth(ctx, keys)
    try:
        assert auth.listed() == ["stern-a"]
        good, ep_good = publisher(ctx, keys, "stern-a")
        assert received(ctx, auth, ep_good, good) > 0
        # it even knows the hub's public key
        (stranger / "hub.key").write_bytes((keys / "hub.key").read_bytes())
        bad, ep_bad = publisher(ctx, stranger, "stern-a")
        assert received(ctx, auth, ep_bad, bad) == 0
        plain, ep_plain = publisher(ctx, None, "stern-a")
        assert received(ctx, auth, ep_plain, plain) == 0
        for s in (good, bad, plain):
            s.close(0)
    finally:
        auth.stop()
        ctx.destroy(linger=0)


def test_keys_are_private_and_never_overwritten(tmp_path):
    keys = tmp_path / "keys"
    r = topside("keys", "--out", keys, "--camera", "drone-a", "--camera", "stern-a")
    assert r.returncode == 0, r.stderr
    assert "copy" in r.stdout  # what goes to which host
    for secret in keys.rglob("*.key_secret"):
        assert stat.S_IMODE(secret.stat().st_mode) == 0o600
    for folder in (keys, keys / "workers", keys / "authorized"):
        assert stat.S_IMODE(folder.stat().st_mode) == 0o700
    assert sorted(p.name for p in (keys / "authorized").iterdir()) == ["drone-a.key", "stern-a.key"]
    r = topside("keys", "--out", keys, "--camera", "drone-a")
    assert r.returncode == 2 and "never overwritten" in r.stderr
    r = topside("keys", "--out", keys, "--camera", "drone-d1")  # a new worker beside the rest
    assert r.returncode == 0 and (keys / "authorized" / "drone-d1.key").exists()


def test_a_missing_or_garbled_key_says_which_file(tmp_path):
    with pytest.raises(KeysError, match="no folder of worker keys"):
        HubAuth(zmq.Context.instance(), tmp_path)
    make_keys(tmp_path, ["c1"])
    (tmp_path / "hub.key").write_text("garbage")
    with pytest.raises(KeysError, match=r"hub\.key: not a CURVE key file"):
        HubAuth(zmq.Context.instance(), tmp_path)


ROOT = Path(__file__).resolve().parents[1]
FOLDERS = ("console", "worker", "db", "bench", "tests")
SOURCES = sorted(p for folder in FOLDERS for p in (ROOT / folder).rglob("*.py"))


def test_no_pickle_anywhere():
    """Messages, stores and files are data: no module unpickles anything (pickle, its kin,
    pyzmq's *_pyobj, numpy's allow_pickle)."""
    banned = re.compile(
        r"^\s*(import|from)\s+(c?pickle|dill|shelve|joblib|cloudpickle)\b"
        r"|_py"
        "obj\\(|allow_pick"
        "le\\s*=\\s*True",
        re.M,
    )  # split so this file does not match itself
    found = [f"{p.relative_to(ROOT)}: {m.group(0).strip()}" for p in SOURCES
             for m in banned.finditer(p.read_text())]  # fmt: skip
    assert len(SOURCES) > 50 and found == []


def test_every_socket_binds_to_this_host_by_default(tmp_path):
    """What a user does not set listens on 127.0.0.1 only: the hub's publish and control
    sockets, each worker's (a camera without an endpoint in the site), the console's web
    server; and no source binds a wildcard address."""
    from console.cli import build_parser
    from console.hub import DEFAULT_PUBLISH, control_for
    from db.site import camera_endpoint, parse_site
    from tests.test_site import example_text, write_site

    parser = build_parser()
    publish = parser.parse_args(["hub"]).publish
    assert publish == DEFAULT_PUBLISH == "tcp://127.0.0.1:5600"
    assert control_for(publish) == "tcp://127.0.0.1:5601"
    console = parser.parse_args(["console"])
    assert console.hub == publish and console.host == "127.0.0.1"
    site = parse_site(write_site(tmp_path, example_text()))
    assert all(not c.endpoint for c in site.cameras)
    assert {camera_endpoint(site, c).rpartition(":")[0] for c in site.cameras} == {
        "tcp://127.0.0.1"
    }
    wildcard = re.compile(r"tcp://(\*|0\.0\.0\.0|\[::\])|[\"']0\.0\.0\.0[\"']")
    product = [p for p in SOURCES if p.parts[len(ROOT.parts)] in ("console", "worker", "db")]
    assert [str(p) for p in product if wildcard.search(p.read_text())] == []
