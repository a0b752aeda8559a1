"""How antiflock's processes are set up: one address-space layout for the children a
ProcessGroup starts, and the event loop the world and the agents run on."""

from __future__ import annotations

import asyncio
import sys
from pathlib import Path

import pytest

from deploy.cli import LOOP_ENV, run_async
from deploy.procs import ASLR_ENV, ProcessGroup, fixed_layout

linux_only = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="personality(2) is Linux-only")

# prints the child's personality flags and where its interpreter binary is mapped
_PROBE = ("print('LAYOUT', open('/proc/self/personality').read().strip(), "
          "open('/proc/self/maps').readline().split('-')[0], flush=True)")


def _layout(pg: ProcessGroup, name: str) -> tuple[int, str]:
    line = pg.start(name, [sys.executable, "-c", _PROBE], pipe_stdout=True).wait_line(
        lambda s: s.startswith("LAYOUT"), timeout=20)
    _, flags, base = line.split()
    return int(flags, 16), base


def _own_personality() -> int:
    return int(Path("/proc/thread-self/personality").read_text(), 16)


@linux_only
def test_children_share_one_layout_and_the_parent_keeps_its_own(pg, monkeypatch):
    monkeypatch.delenv(ASLR_ENV, raising=False)
    before = _own_personality()
    (f1, base1), (f2, base2) = _layout(pg, "a"), _layout(pg, "b")
    assert f1 & 0x0040000 and f2 & 0x0040000  # ADDR_NO_RANDOMIZE
    assert base1 == base2
    assert _own_personality() == before  # only children get the flag


@linux_only
def test_aslr_keep_leaves_children_randomised(pg, monkeypatch):
    monkeypatch.setenv(ASLR_ENV, "keep")
    flags, _ = _layout(pg, "a")
    assert not flags & 0x0040000
    with fixed_layout() as applied:
        assert applied is False


@linux_only
def test_fixed_layout_restores_the_flag_even_when_the_block_raises(monkeypatch):
    monkeypatch.delenv(ASLR_ENV, raising=False)
    before = _own_personality()
    with pytest.raises(RuntimeError), fixed_layout() as applied:
        assert applied is True
        assert _own_personality() & 0x0040000
        raise RuntimeError("spawn failed")
    assert _own_personality() == before


async def _loop_module() -> str:
    return type(asyncio.get_running_loop()).__module__


@pytest.mark.skipif(sys.platform == "win32", reason="uvloop (a dependency elsewhere) does not run on Windows")
def test_lockstep_worlds_and_agents_run_on_uvloop_unless_told_otherwise(monkeypatch):
    monkeypatch.delenv(LOOP_ENV, raising=False)
    assert run_async(_loop_module()).startswith("uvloop")
    assert run_async(_loop_module(), fast_loop=False).startswith("asyncio")  # the realtime world
    monkeypatch.setenv(LOOP_ENV, "asyncio")
    assert run_async(_loop_module()).startswith("asyncio")
