"""Secure mode end to end: `antiflock secure init`, then `antiflock run --secure` on the
embedded router with mutual TLS and the access control of docs/security.md.

The rogue clients of tests/rogue.py attack a secure run holding *someone else's*
credentials (a monitor's, another agent's): every forgery the default run had to detect or
reject is stopped by the router before it reaches anybody, so the run is the single-process
one byte for byte, nobody received anything to reject, and even the copycat that broke the
default run cannot answer for agent 3. Without a certificate of the run's CA a client cannot
connect at all. A missing, expired, foreign or misnamed certificate is one line and nothing
starts.
"""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys
import threading
from datetime import UTC, datetime, timedelta
from pathlib import Path

import pytest
import zenoh

from antiflock_agents.bus import zenoh_config
from deploy.scenario import load_scenario
from deploy.secure import SecureDir

from .rogue import Rogue
from .test_rogue import SCENARIO, _inproc, _run_argv, _same_run
from .test_secure import mint
from .zharness import cli_child, launcher_ready, leftovers

pytestmark = pytest.mark.integration


def _secure_init(d: Path, *extra: str) -> SecureDir:
    proc = subprocess.run([sys.executable, "-m", "deploy.cli", "secure", "init", str(d), "--uavs", "5", *extra],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    return SecureDir.load(d)


def _client(sd: SecureDir, identity: str, ep: str) -> zenoh.Config:
    return zenoh_config(connect=[ep], overrides=sd.client_config(identity))


@pytest.mark.long
async def test_a_secure_run_stops_every_forgery_at_the_router(tmp_path):
    sd = _secure_init(tmp_path / "pki", "--monitors", "2")
    scenario = tmp_path / "s.toml"
    scenario.write_text(SCENARIO)
    out = tmp_path / "run"
    with cli_child(_run_argv(scenario, out, "--secure", str(sd.path)), leftovers_of=str(out)) as proc:
        async with asyncio.timeout(240):
            run_id, ep = launcher_ready(proc, 60)
            assert ep.startswith("tls/127.0.0.1:")
            # a plain client, and one with a certificate of another CA, cannot even connect
            with pytest.raises(zenoh.ZError):
                zenoh.open(zenoh_config(connect=[ep.replace("tls/", "tcp/")]))
            other = _secure_init(tmp_path / "other-pki")
            with pytest.raises(zenoh.ZError):
                zenoh.open(_client(other, "monitor-0", ep))
            rogues = [Rogue(_client(sd, "monitor-1", ep), run_id), Rogue(_client(sd, "agent-4", ep), run_id)]
            stop = threading.Event()
            workers = [threading.Thread(target=r.barrage, args=(stop,), daemon=True) for r in rogues]
            workers += [threading.Thread(target=r.copycat, args=(stop,), daemon=True) for r in rogues]
            for w in workers:
                w.start()
            try:
                rc = await asyncio.to_thread(proc.wait)
            finally:
                stop.set()
                for w in workers:
                    await asyncio.to_thread(w.join, 30)
                for r in rogues:
                    r.close()
    assert leftovers(str(out)) == []
    assert all(r.rounds >= 5 for r in rogues), [r.rounds for r in rogues]  # both barrages ran during the mission
    s = json.loads((out / "summary.json").read_text())
    assert rc == 0 and s["complete"] and s["ticks"] == 4501, s.get("incomplete_because")
    _same_run(out, _inproc(load_scenario(scenario).spec, tmp_path / "inproc"))
    # nothing forged got through to anybody: nobody had anything to reject
    assert s["messages_rejected"] == 0, s["rejected_reasons"]
    assert all(a["messages_rejected"] == 0 for a in s["agents"].values()), {
        i: a["rejected_reasons"] for i, a in s["agents"].items()}
    assert s["supervisor_rejected"] == {} and s["supervisor_actions"] == ["restart 4"]
    events = {json.loads(x)["event"] for x in (out / "events.jsonl").read_text().splitlines()}
    assert not events & {"duplicate_agent_refused", "duplicate_world_refused"}


@pytest.mark.parametrize("damage, words", [
    ("missing", "agent-2.pem: certificate is missing"),
    ("expired", "agent-2.pem: certificate expired"),
    ("foreign", "not signed by this directory's CA"),
    ("misnamed", "is made for 'agent-1' (its CN), not for 'agent-2'"),
])
def test_a_bad_certificate_is_one_line_and_nothing_starts(tmp_path, damage, words):
    sd = _secure_init(tmp_path / "pki")
    cert = sd.path / "agent-2.pem"
    if damage == "missing":
        cert.unlink()
    elif damage == "expired":
        now = datetime.now(UTC)
        mint(sd.path, "agent-2", not_before=now - timedelta(days=3), not_after=now - timedelta(days=1))
    elif damage == "foreign":
        other = _secure_init(tmp_path / "other")
        cert.write_bytes((other.path / "agent-2.pem").read_bytes())
        (sd.path / "agent-2.key").write_bytes((other.path / "agent-2.key").read_bytes())
    else:
        cert.write_bytes((sd.path / "agent-1.pem").read_bytes())
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "deploy.cli", "run", "--secure", str(sd.path), "--duration", "5",
                           "--out", str(out), "--quiet", "--no-plots"], cwd=tmp_path, capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and words in lines[0], proc.stderr
    assert not (out / "logs").exists() and leftovers(str(out)) == []
    # the agent started by hand refuses the same way
    agent = subprocess.run([sys.executable, "-m", "deploy.cli", "agent", "--id", "2", "--run-id", "t1", "--secure",
                            str(sd.path), "--connect", "tls/127.0.0.1:1"], capture_output=True, text=True, timeout=60)
    assert agent.returncode == 2 and words in agent.stderr and len(agent.stderr.strip().splitlines()) == 1
