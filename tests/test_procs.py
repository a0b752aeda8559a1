"""How antiflock's processes are set up: the address-space layout of the children a
ProcessGroup starts (randomised, unless the benchmarking switch asks for one fixed
layout), the environment read once at the command boundary, and the event loop the
world and the agents run on."""

from __future__ import annotations

import asyncio
import sys
from pathlib import Path

import pytest

from deploy.environment import Environment, run_async, zenoh_runtime
from deploy.procs import ProcessGroup, fixed_layout

linux_only = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="personality(2) is Linux-only")

# prints the child's personality flags, where its interpreter binary is mapped, and ZENOH_RUNTIME
_PROBE = ("import os; print('LAYOUT', open('/proc/self/personality').read().strip(), "
          "open('/proc/self/maps').readline().split('-')[0], os.environ.get('ZENOH_RUNTIME', '-').replace(' ', ''),"
          " flush=True)")


def _layout(pg: ProcessGroup, name: str) -> tuple[int, str, str]:
    line = pg.start(name, [sys.executable, "-c", _PROBE], pipe_stdout=True).wait_line(
        lambda s: s.startswith("LAYOUT"), timeout=20)
    _, flags, base, runtime = line.split()
    return int(flags, 16), base, runtime


def _own_personality() -> int:
    return int(Path("/proc/thread-self/personality").read_text(), 16)


@linux_only
def test_children_keep_address_space_randomisation_by_default(pg):
    (f1, base1, _), (f2, base2, _) = _layout(pg, "a"), _layout(pg, "b")
    assert not f1 & 0x0040000 and not f2 & 0x0040000  # no ADDR_NO_RANDOMIZE
    assert base1 != base2  # two randomised layouts (2^-28 chance to coincide)


@linux_only
def test_the_benchmarking_switch_gives_children_one_layout_and_the_parent_keeps_its_own(tmp_path):
    before = _own_personality()
    with ProcessGroup(tmp_path / "logs", fixed_layout=True) as pg:
        (f1, base1, _), (f2, base2, _) = _layout(pg, "a"), _layout(pg, "b")
    assert f1 & 0x0040000 and f2 & 0x0040000
    assert base1 == base2
    assert _own_personality() == before  # only children get the flag


@linux_only
def test_fixed_layout_restores_the_flag_even_when_the_block_raises():
    before = _own_personality()
    with pytest.raises(RuntimeError), fixed_layout() as applied:
        assert applied is True
        assert _own_personality() & 0x0040000
        raise RuntimeError("spawn failed")
    assert _own_personality() == before
    with fixed_layout(False) as applied:
        assert applied is False and _own_personality() == before


def test_children_get_the_users_zenoh_runtime_never_their_parents_default(tmp_path, monkeypatch):
    monkeypatch.setenv("ZENOH_RUNTIME", zenoh_runtime("run"))  # what main() sets for its own process
    with ProcessGroup(tmp_path / "a") as pg:
        assert _layout(pg, "a")[2] == "-"
    mine = "(app:(worker_threads:3))"
    with ProcessGroup(tmp_path / "b", env=Environment(zenoh_runtime=mine).for_children()) as pg:
        assert _layout(pg, "b")[2] == mine


def test_the_environment_is_read_once_into_parameters():
    env = Environment.read({"ANTIFLOCK_LOOP": " AsyncIO ", "ZENOH_RUNTIME": "(app: (worker_threads: 4))"})
    assert env.loop == "asyncio" and env.zenoh_runtime == "(app: (worker_threads: 4))"
    assert Environment.read({}) == Environment()
    assert zenoh_runtime("router") == "(app: (worker_threads: 2))"  # its own pools: see environment.py
    assert "handover: app" in zenoh_runtime("agent") and "worker_threads: 1" in zenoh_runtime("agent")


async def _loop_module() -> str:
    return type(asyncio.get_running_loop()).__module__


@pytest.mark.skipif(sys.platform == "win32", reason="uvloop (a dependency elsewhere) does not run on Windows")
def test_lockstep_worlds_and_agents_run_on_uvloop_unless_told_otherwise():
    assert run_async(_loop_module(), loop="").startswith("uvloop")
    assert run_async(_loop_module(), fast_loop=False, loop="").startswith("asyncio")  # the realtime world
    assert run_async(_loop_module(), loop="asyncio").startswith("asyncio")


def test_a_launcher_compiles_its_packages_once_so_children_load_bytecode(tmp_path, monkeypatch):
    """Children under PYTHONDONTWRITEBYTECODE run the bytecode the launcher wrote, not their
    own compile of the source: the source is changed after compiling, keeping its size and
    time (what the cache is checked against), so only a child that loads the cache sees 1."""
    import os
    import subprocess

    from deploy.procs import compile_packages

    pkg = tmp_path / "probe_pkg"
    pkg.mkdir()
    src = pkg / "__init__.py"
    src.write_text("X = 1\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(sys, "dont_write_bytecode", True)
    compile_packages(["probe_pkg"])
    st = src.stat()
    src.write_text("X = 2\n")
    os.utime(src, ns=(st.st_atime_ns, st.st_mtime_ns))
    env = {**os.environ, "PYTHONDONTWRITEBYTECODE": "1", "PYTHONPATH": str(tmp_path)}
    out = subprocess.run([sys.executable, "-c", "import probe_pkg; print(probe_pkg.X)"], env=env,
                         capture_output=True, text=True, timeout=30, check=True).stdout
    assert out.strip() == "1"


def test_the_packages_compiled_for_children_are_the_packages_the_project_installs():
    """`compile_once` names the project's packages itself (an installed wheel has no
    pyproject.toml to read them from); this keeps the two lists one."""
    import tomllib

    from deploy import procs

    project = tomllib.loads((Path(__file__).resolve().parent.parent / "pyproject.toml").read_text())
    assert sorted(procs._PACKAGES) == sorted(project["tool"]["setuptools"]["packages"])
    assert sorted(procs._PACKAGES) == sorted(project["tool"]["mypy"]["packages"])
