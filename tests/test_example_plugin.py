"""The example plug-in (examples/antiflock_claims), installed as a user would install it —
into a directory of its own, found through its entry point — and run by name: through the
conformance kit, in the single-process engine, and as real agent processes over Zenoh,
the two engines giving byte-identical trajectories in lockstep."""

from __future__ import annotations

import asyncio
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from .zharness import cli_child, leftovers

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parent.parent
EXAMPLE = ROOT / "examples" / "antiflock_claims"


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The example installed with pip into its own directory (no network: no build isolation,
    no dependencies), as `pip install` would put it in a site-packages."""
    target = tmp_path_factory.mktemp("site")
    src = tmp_path_factory.mktemp("src") / "antiflock_claims"
    shutil.copytree(EXAMPLE, src, ignore=shutil.ignore_patterns("build", "*.egg-info", "__pycache__"))
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation",
                    "--no-index", "--target", str(target), str(src)], check=True, timeout=120,
                   capture_output=True)  # from a copy: a build leaves files beside the sources
    assert list(target.glob("antiflock_claims-*.dist-info/entry_points.txt"))
    return target


def _env(site: Path) -> dict[str, str]:
    return {"PYTHONPATH": os.pathsep.join([str(site), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep)}


def _cli(site: Path, *argv: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "deploy.cli", *argv], env={**os.environ, **_env(site)},
                          capture_output=True, text=True, timeout=timeout)


def test_the_project_does_not_import_the_example():
    for package in ("antiflock_agents", "sim_world", "deploy", "bench"):
        for f in (ROOT / package).rglob("*.py"):
            assert "antiflock_claims" not in f.read_text(), f


def test_installed_it_is_listed_and_conforms(site):
    listed = _cli(site, "policy", "list")
    assert listed.returncode == 0 and "claims  (antiflock_claims.policy:ClaimPolicy, from antiflock-claims)" \
        in listed.stdout, listed
    checked = _cli(site, "policy", "check", "claims")
    assert checked.returncode == 0 and "policy claims: conforms" in checked.stdout, checked.stdout
    assert _cli(site, "policy", "check", "claims", "--option", "keep_out=-1").returncode == 1
    # not installed: the same name is one clear line before anything starts
    plain = subprocess.run([sys.executable, "-m", "deploy.cli", "run", "--policy", "claims", "--engine", "inproc",
                            "--duration", "5", "--quiet", "--no-plots"], capture_output=True, text=True, timeout=60)
    assert plain.returncode == 2 and plain.stderr.strip().splitlines() == [
        "antiflock run: error: policy: unknown policy 'claims' (known: antiflock, random, sweep; or give "
        "package.module:Class)"]


async def test_both_engines_fly_it_identically_with_its_payload_through_the_radio(site, tmp_path):
    scenario = tmp_path / "claims.toml"
    scenario.write_text('seed = 5\n[mission]\nduration = 60.0\nstop_coverage = false\n[uavs]\ncount = 4\n'
                        'policy = "claims"\n[policy.claims]\nkeep_out = 250.0\n[radio]\nloss = 0.2\n')
    inproc = _cli(site, "run", str(scenario), "--engine", "inproc", "--out", str(tmp_path / "inproc"), "--quiet",
                  "--no-plots")
    assert inproc.returncode == 0, inproc.stderr
    out = tmp_path / "zenoh"
    with cli_child([sys.executable, "-m", "deploy.cli", "run", str(scenario), "--out", str(out), "--quiet",
                    "--no-plots"], leftovers_of=str(out), env=_env(site)) as proc:
        async with asyncio.timeout(180):
            rc = await asyncio.to_thread(proc.wait)
    assert leftovers(str(out)) == []
    s = json.loads((out / "summary.json").read_text())
    assert rc == 0 and s["complete"], s.get("incomplete_because")
    assert s["agent_exit_codes"] == {f"agent-{i}": 0 for i in range(4)}
    assert (out / "trajectory.csv").read_bytes() == (tmp_path / "inproc" / "trajectory.csv").read_bytes()
    with np.load(out / "maps.npz") as a, np.load(tmp_path / "inproc" / "maps.npz") as b:
        assert all(np.array_equal(a[k], b[k]) for k in a.files)
    # the announcements travelled in the beacons: bytes beyond what the same swarm sends without them
    resolved = json.loads((out / "scenario.json").read_text())
    assert resolved["policies"] == ["claims"] and resolved["policy_options"] == {"claims": {"keep_out": 250.0}}
    assert s["bytes_per_uav_s"] > 0 and s["payloads_refused"] == 0


def test_the_worked_example_in_the_docs_is_the_example_s_code():
    doc = (ROOT / "docs" / "api.md").read_text()
    code = (EXAMPLE / "antiflock_claims" / "policy.py").read_text()
    assert f"```python\n{code}```\n" in doc
