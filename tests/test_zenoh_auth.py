"""Zenoh sessions as the swarm configures them, against a real `dorl router` process: user/password
authentication refuses strangers, liveliness history shows who is already there."""

from __future__ import annotations

import subprocess
import threading

import pytest
from cli_helpers import dorl

from dorl_runtime.agent.zconf import Credentials, ZenohOptions, build_config, open_session
from dorl_runtime.swarm.children import Children, dorl_command
from dorl_runtime.swarm.processes import free_port
from dorl_runtime.swarm.synthetic import write_synthetic_dataset

pytestmark = pytest.mark.timeout(60)
CREDS = Credentials("dorl", "s3cret-pw")


@pytest.fixture(scope="module")
def router():
    port = free_port()
    env = {"DORL_ZENOH_USER": CREDS.user, "DORL_ZENOH_PASSWORD": CREDS.password, "PATH": "/usr/bin:/bin"}
    import os

    env = {**os.environ, **env}
    with Children() as kids:
        r = kids.spawn("router", dorl_command("router", "--listen", f"tcp/127.0.0.1:{port}"),
                       env=env, stdout=subprocess.PIPE)
        line = r.proc.stdout.readline()  # the router's ready line (bounded by the module timeout)
        assert line.startswith(b"dorl-router ready"), line
        yield f"tcp/127.0.0.1:{port}"


def _client(endpoint: str, creds: Credentials | None) -> ZenohOptions:
    # A short connect timeout: a refused client would otherwise retry for 5 s.
    return ZenohOptions(mode="client", connect=(endpoint,), credentials=creds, connect_timeout_ms=300)


def test_right_credentials_join_and_see_history(router):
    with open_session(_client(router, CREDS)) as a, open_session(_client(router, CREDS)) as b:
        token = a.liveliness().declare_token("dorl/t/alive/1/1")
        seen = threading.Event()
        keys: list[str] = []

        def on_sample(sample):
            keys.append(str(sample.key_expr))
            seen.set()

        sub = b.liveliness().declare_subscriber("dorl/t/alive/*/*", on_sample, history=True)
        try:
            assert seen.wait(10), "the token declared before the subscriber was not reported"
            assert keys == ["dorl/t/alive/1/1"]
        finally:
            sub.undeclare()
            token.undeclare()


@pytest.mark.parametrize("creds", [None, Credentials("dorl", "wrong"), Credentials("intruder", "s3cret-pw")])
def test_strangers_are_refused(router, creds):
    import zenoh

    with pytest.raises(zenoh.ZError):
        open_session(_client(router, creds)).close()


def test_agent_without_credentials_cannot_join(router, tmp_path):
    ds = write_synthetic_dataset(tmp_path / "ds", agents=1, plans=2, dim=8)
    res = subprocess.run(
        dorl_command("agent", "--id", "0", "--connect", router, "--dataset", str(ds),
                     "--user", "dorl", "--password", "wrong", "--connect-timeout-ms", "300"),
        capture_output=True, text=True, timeout=30,
    )
    assert res.returncode == 2
    assert "cannot join the swarm" in res.stderr


def test_config_keys_are_zenoh_keys():
    # insert_json5 refuses unknown keys: building every variant proves the keys exist.
    build_config(ZenohOptions(mode="router", listen=("tcp/127.0.0.1:0",), credentials=CREDS,
                              dictionary_file="/dev/null", lease_ms=1000))
    build_config(ZenohOptions(mode="client", connect=("tls/127.0.0.1:1",), lease_ms=500))
    with pytest.raises(ValueError):
        ZenohOptions(mode="client", connect=())
    with pytest.raises(ValueError):
        ZenohOptions(mode="client", connect=("http://x",))
    with pytest.raises(ValueError):
        Credentials("a:b", "c")


@pytest.mark.starts_no_swarm
def test_a_lone_router_does_not_wait_out_scouting_but_a_joining_one_does():
    # multicast scouting is off, so a lone router's open has nothing to wait 500 ms for; a router
    # with --connect keeps Zenoh's default wait, time to join the routers it names
    lone = build_config(ZenohOptions(mode="router", listen=("tcp/127.0.0.1:0",)))
    joining = build_config(ZenohOptions(mode="router", listen=("tcp/127.0.0.1:0",), connect=("tcp/127.0.0.1:1",)))
    client = build_config(ZenohOptions(mode="client", connect=("tcp/127.0.0.1:1",)))
    assert lone.get_json("scouting/delay") == "0"
    assert joining.get_json("scouting/delay") == client.get_json("scouting/delay") == "null"
    assert lone.get_json("scouting/multicast/enabled") == "false"


def _make_certs(folder) -> tuple[str, str, str]:
    """A throw-away CA and a router certificate for 127.0.0.1, made with openssl."""
    def ossl(*args):
        subprocess.run(["openssl", *args], cwd=folder, check=True, capture_output=True, timeout=60)

    ossl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key", "-out", "ca.pem",
         "-days", "2", "-subj", "/CN=dorl-test-ca")
    ossl("req", "-newkey", "rsa:2048", "-nodes", "-keyout", "router.key", "-out", "router.csr",
         "-subj", "/CN=127.0.0.1")
    (folder / "ext.cnf").write_text("subjectAltName=IP:127.0.0.1\n")
    ossl("x509", "-req", "-in", "router.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial",
         "-out", "router.pem", "-days", "2", "-extfile", "ext.cnf")
    return str(folder / "ca.pem"), str(folder / "router.pem"), str(folder / "router.key")


@pytest.mark.skipif(__import__("shutil").which("openssl") is None, reason="needs openssl to make certificates")
def test_tls_with_credentials(tmp_path):
    from dorl_runtime.agent.zconf import TlsFiles

    ca, cert, key = _make_certs(tmp_path)
    port = free_port()
    dictionary = CREDS.write_dictionary(tmp_path / "users.txt")
    router = ZenohOptions(mode="router", listen=(f"tls/127.0.0.1:{port}",), tls=TlsFiles(ca, cert, key),
                          dictionary_file=str(dictionary))
    client = dict(mode="client", connect=(f"tls/127.0.0.1:{port}",), connect_timeout_ms=2000)
    with open_session(router):
        with open_session(ZenohOptions(**client, tls=TlsFiles(ca), credentials=CREDS)):
            pass  # TLS handshake and user/password both accepted
        import zenoh

        with pytest.raises(zenoh.ZError):  # right CA, wrong password
            open_session(ZenohOptions(**client, tls=TlsFiles(ca), credentials=Credentials("dorl", "x"))).close()


# --- a router without credentials is loopback-only unless asked ---------------------------------


def _no_credentials_env() -> dict:
    import os

    return {k: v for k, v in os.environ.items() if k not in ("DORL_ZENOH_USER", "DORL_ZENOH_PASSWORD")}


def test_open_router_off_loopback_is_refused(monkeypatch):
    monkeypatch.delenv("DORL_ZENOH_USER", raising=False)
    monkeypatch.delenv("DORL_ZENOH_PASSWORD", raising=False)
    port = free_port()
    res = dorl("router", "--listen", f"tcp/0.0.0.0:{port}", check=False, timeout=30)
    assert res.returncode == 2 and "Traceback" not in res.stderr
    assert f"--listen tcp/0.0.0.0:{port}: a router without credentials" in res.stderr
    assert "--allow-open" in res.stderr and len(res.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize("args, listen", [
    ([], "tcp/127.0.0.1:7447"),  # the default without credentials
    (["--listen", "tcp/0.0.0.0:{port}", "--allow-open"], "tcp/0.0.0.0:{port}"),  # asked for explicitly
])
def test_open_router_listens_where_allowed(args, listen):
    import socket

    port = free_port()
    if not args:  # the default port: skip when something on this machine already holds it
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", 7447))
            except OSError:
                pytest.skip("port 7447 is taken on this machine")
    with Children() as kids:
        r = kids.spawn("router", dorl_command("router", *[a.format(port=port) for a in args]),
                       env=_no_credentials_env(), stdout=subprocess.PIPE)
        line = r.proc.stdout.readline().decode()  # the ready line (bounded by the module timeout)
        assert line.startswith("dorl-router ready") and line.strip().endswith(f"listen={listen.format(port=port)}"), line


def test_credentials_for_a_swarm_by_hand_make_a_router_that_enforces_roles(tmp_path):
    # GIVEN every role's password written by `dorl swarm credentials`, and a router enforcing them
    out = tmp_path / "creds"
    dorl("swarm", "credentials", "--swarm", "hand", "--agents", "3", "--out", str(out))
    assert oct((out / "agent-1.password").stat().st_mode & 0o777) == "0o600"

    def creds(user: str) -> Credentials:
        return Credentials(user, (out / f"{user}.password").read_text().strip())

    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    with Children() as kids:
        r = kids.spawn("router", dorl_command("router", "--listen", endpoint, "--auth-file", str(out / "users.txt"),
                                              "--roles", "hand"), env=_no_credentials_env(), stdout=subprocess.PIPE)
        assert r.proc.stdout.readline().startswith(b"dorl-router ready")
        with open_session(_client(endpoint, creds("operator"))) as op, \
                open_session(_client(endpoint, creds("agent-1"))) as agent:
            got: list[str] = []
            arrived = threading.Event()

            def on_sample(sample):
                got.append(str(sample.key_expr))
                if str(sample.key_expr).endswith("/report/1"):
                    arrived.set()

            sub = op.declare_subscriber("dorl/hand/**", on_sample)
            try:
                # the subscription reaches the router asynchronously: probe until it delivers
                for _ in range(100):
                    agent.put("dorl/hand/report/1", b"probe")
                    if arrived.wait(0.1):
                        break
                assert arrived.is_set(), "the operator's subscription never delivered"
                got.clear()
                arrived.clear()
                # WHEN agent 1 puts on the orchestrator's ctl, on agent 0's report and on its own
                agent.put("dorl/hand/ctl", b"stop")
                agent.put("dorl/hand/report/0", b"forged")
                agent.put("dorl/hand/report/1", b"mine")  # one session, one link: it comes after the others
                assert arrived.wait(10)
            finally:
                sub.undeclare()
        # THEN only its own key reached the operator; a wrong agent password is refused outright
        assert set(got) == {"dorl/hand/report/1"}, got  # (a late probe may repeat it)
        with pytest.raises(Exception):
            open_session(_client(endpoint, Credentials("agent-1", "not-its-password"))).close()
