"""Bad input to the real command line: refused cleanly, before anything starts.

Every case runs ``python -m deploy.cli …`` as a subprocess in a fresh directory and
checks that the command

* exits with a non-zero status (and is not killed by a signal),
* prints no traceback,
* names the option or field and the problem (a distinctive substring of the message),
* says so briefly: one line; a scenario file's mistakes one line each, then
  "… nothing was started",
* starts nothing: no ``runs/`` directory, no file in ``--out``, and no live process left
  that mentions the test's directory on its command line or runs in it.

``run`` cases get ``--out <tmp>/out`` (the marker) and a short ``--duration``, so that a
bad value that slips through ends soon instead of flying a 20-minute mission.
"""

from __future__ import annotations

import contextlib
import json
import os
import random
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from antiflock_agents.mission import LIMITS, MissionSpec
from deploy.launcher import MAX_PROCESSES
from deploy.scenario import MAX_FILE_BYTES, MAX_SPEED

TIMEOUT_S = 60
MAX_LINE = 300  # characters in one line of an error message
NOTHING_STARTED = "nothing was started"


# -- helpers ------------------------------------------------------------------------------


def _live(tmp_path: Path) -> list[tuple[int, str]]:
    """(pid, command line) of live processes that mention ``tmp_path`` or run in it."""
    marker = str(tmp_path)
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            if (entry / "stat").read_text().rsplit(")", 1)[1].split()[0] == "Z":
                continue  # a zombie has ended; its parent reaps it
            cmd = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace").strip()
            cwd = os.readlink(entry / "cwd")
        except OSError:  # gone meanwhile, or not ours to read
            continue
        if marker in cmd or cwd == marker or cwd.startswith(marker + os.sep):
            found.append((int(entry.name), cmd))
    return found


def leftovers(tmp_path: Path, grace_s: float = 3.0) -> list[str]:
    """Command lines of processes still alive ``grace_s`` after the command exited."""
    deadline = time.monotonic() + grace_s
    while (live := _live(tmp_path)) and time.monotonic() < deadline:
        time.sleep(0.1)
    return [cmd for _, cmd in live]


def cli(tmp_path: Path, *args: str) -> subprocess.CompletedProcess[str]:
    """Run the CLI in ``tmp_path``; on a timeout, stop what it left behind (by pid) and fail."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("ANTIFLOCK_")}
    try:
        return subprocess.run([sys.executable, "-m", "deploy.cli", *args], cwd=tmp_path, env=env,
                              capture_output=True, text=True, timeout=TIMEOUT_S)
    except subprocess.TimeoutExpired as exc:
        left = _live(tmp_path)
        for pid, _ in left:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, 9)
        pytest.fail(f"`antiflock {' '.join(args)}` still running after {TIMEOUT_S} s (bad input accepted?); "
                    f"stopped {len(left)} leftover processes; stderr so far:\n{exc.stderr}")


def run_args(tmp_path: Path, *args: str) -> list[str]:
    """``run`` with the output marker and, unless the case sets one, a short duration."""
    extra = [] if "--duration" in args else ["--duration", "10"]
    return ["run", *args, "--out", str(tmp_path / "out"), *extra, "--no-plots", "--quiet"]


def assert_refused(tmp_path: Path, args: list[str], *needles: str, problems: int = 0) -> None:
    """Run ``antiflock args`` and check the refusal: see the module docstring. ``needles``
    must all appear in stderr (case-insensitively). ``problems``: a scenario file's error,
    that many problem lines followed by the "nothing was started" line (0: one line)."""
    proc = cli(tmp_path, *args)
    err = proc.stderr
    lines = err.strip().splitlines()
    wrong = []
    if proc.returncode <= 0:
        wrong.append(f"exit status {proc.returncode}, expected a refusal (> 0; 2 for bad input)")
    if "Traceback" in err or "Traceback" in proc.stdout:
        wrong.append("a traceback")
    missing = [n for n in needles if n.lower() not in err.lower()]
    if missing:
        wrong.append(f"the message does not say {missing}")
    expected_lines = problems + 1 if problems else 1
    if len(lines) != expected_lines:
        wrong.append(f"{len(lines)} lines of stderr, expected {expected_lines}")
    elif problems and NOTHING_STARTED not in lines[-1]:
        wrong.append(f"the last line does not say {NOTHING_STARTED!r}")
    if any(len(line) > MAX_LINE for line in lines):
        wrong.append(f"a line longer than {MAX_LINE} characters")
    if (tmp_path / "runs").exists():
        wrong.append("a runs/ directory was created")
    written = sorted(str(p.relative_to(tmp_path)) for p in (tmp_path / "out").rglob("*") if p.is_file())
    if written:
        wrong.append(f"files were written in --out: {written[:8]}")
    left = leftovers(tmp_path)
    if left:
        wrong.append(f"processes were left running: {left}")
    assert not wrong, (f"`antiflock {' '.join(args)}`: " + "; ".join(wrong)
                       + f"\n--- exit status {proc.returncode}; stderr:\n{err}--- stdout:\n{proc.stdout}")


# -- inputs ---------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def huge_toml(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 50 MB scenario: a valid header, then one huge comment (shared: it is slow to write)."""
    path = tmp_path_factory.mktemp("huge") / "huge.toml"
    with open(path, "w") as f:
        f.write('name = "huge"\n[uavs]\ncount = 5\n# ')
        chunk = "x" * (1024 * 1024)
        for _ in range(50):
            f.write(chunk)
        f.write("\n")
    assert path.stat().st_size > 50 * 1024 * 1024 > MAX_FILE_BYTES
    return path


def binary_toml(tmp_path: Path) -> Path:
    path = tmp_path / "x.toml"
    rng = random.Random(7)
    path.write_bytes(bytes(rng.randrange(256) for _ in range(512)) + b"\xff\xfe\x00\xff")
    return path


def covered_toml(tmp_path: Path) -> Path:
    """An obstacle over the whole (default 2000 × 2000 m) area."""
    path = tmp_path / "covered.toml"
    path.write_text('name = "covered"\n\n[[obstacles]]\ntype = "rect"\nmin = [-10, -10]\nmax = [3000, 3000]\n')
    return path


def resolved_json(tmp_path: Path, change: str) -> Path:
    """A resolved scenario (as ``scenario resolve`` writes it) with one thing wrong."""
    d = MissionSpec(duration_s=10.0).to_dict() | {"engine": "zenoh"}
    if change == "k_s":
        d["params"]["k_s"] = "x"
    elif change.startswith("radio-"):  # a comparison of a string or list raised TypeError; a boolean passed
        key, value = {"radio-bandwidth": ("bandwidth_bps", "x"), "radio-range": ("range_m", [1]),
                      "radio-loss": ("loss", True), "radio-ticks": ("latency_ticks", True)}[change]
        d["radio"][key] = value
    elif change == "name-path":
        d["name"] = "../../x"
    elif change == "unknown":
        d["no_such_field"] = 1
    text = json.dumps(d, indent=2)
    if change == "bigint":
        text = text.replace('"duration_s": 10.0', '"duration_s": 1' + "0" * 400)
    if change == "nan":
        assert '"duration_s": 10.0' in text
        text = text.replace('"duration_s": 10.0', '"duration_s": NaN')
    path = tmp_path / f"{change}.json"
    path.write_text(text)
    return path


# -- the cases ------------------------------------------------------------------------------

SPEED_RANGE = f"(0, {MAX_SPEED:g}]"
BIG = "1" + "0" * 400  # an integer no float holds: a float conversion of it raises OverflowError


@pytest.mark.parametrize(("args", "needles"), [
    pytest.param(["--clock", "realtime", "--speed", "0"], ["--speed", SPEED_RANGE], id="speed-0"),
    pytest.param(["--clock", "realtime", "--speed", "nan"], ["--speed", SPEED_RANGE, "nan"], id="speed-nan"),
    pytest.param(["--clock", "realtime", "--speed", "-1"], ["--speed", SPEED_RANGE], id="speed-negative"),
    pytest.param(["--uavs", "0"], ["--uavs", f"[1, {LIMITS['uavs']}]"], id="uavs-0"),
    pytest.param(["--duration", "-5"], ["--duration", "(0, "], id="duration-negative"),
    pytest.param(["--duration", "1e-320"], ["duration", "at least one tick"], id="duration-below-a-tick"),
    pytest.param(["--target", "2"], ["--target", "[0, 1]"], id="target-2"),
    pytest.param(["--radio-loss", "1.5"], ["--radio-loss", "[0, 1]"], id="radio-loss-1.5"),
    pytest.param(["--deadline", "0"], ["--deadline", "(0, "], id="deadline-0"),
    # integers no float holds: compared exactly, not converted (an OverflowError before)
    pytest.param(["--uavs", BIG], ["--uavs", f"[1, {LIMITS['uavs']}]"], id="uavs-huge"),
    pytest.param(["--seed", BIG], ["--seed", "[0, 9.22337e+18]"], id="seed-huge"),
    # a latency of that many ticks was accepted and overflowed in the middle of the run
    pytest.param(["--radio-latency", f"{BIG}t"], ["radio.latency", "[1, 1e+09]"], id="latency-ticks-huge"),
    # int() and float() take other scripts' digits, underscores and blanks: a number here is ASCII
    pytest.param(["--uavs", "\u0661"], ["--uavs", "an integer expected"], id="uavs-arabic-indic-digit"),
    pytest.param(["--uavs", "1_0"], ["--uavs", "an integer expected", "1_0"], id="uavs-underscore"),
    pytest.param(["--duration", " 5"], ["--duration", "a number expected"], id="duration-blank"),
    pytest.param(["--duration", "\u0665"], ["--duration", "a number expected"], id="duration-digit"),
    # more digits than Python converts: a traceback before
    pytest.param(["--radio-latency", "1" * 5000 + "t"], ["radio.latency", "cannot read"], id="latency-digits"),
])
def test_run_flag_out_of_range(tmp_path, args, needles):
    assert_refused(tmp_path, run_args(tmp_path, *args), *needles)


@pytest.mark.parametrize("engine", ["zenoh", "inproc"])
def test_run_uavs_over_the_mission_limit(tmp_path, engine):
    assert_refused(tmp_path, run_args(tmp_path, "--engine", engine, "--uavs", "100000"),
                   "--uavs", str(LIMITS["uavs"]))


def test_run_uavs_over_the_process_limit(tmp_path):
    """Within LIMITS["uavs"] but more agent processes than one machine's launcher starts."""
    assert_refused(tmp_path, run_args(tmp_path, "--uavs", str(MAX_PROCESSES + 1)),
                   "--uavs", f"limit of {MAX_PROCESSES}")


def test_run_area_over_the_cells_limit(tmp_path):
    assert_refused(tmp_path, run_args(tmp_path, "--set", "area_w=1e7"), "cells", f"limit of {LIMITS['cells']}")


@pytest.mark.parametrize(("setting", "needles"), [
    pytest.param("nosuchparam=1", ["nosuchparam", "not a setting"], id="unknown-param"),
    pytest.param("k_s=abc", ["k_s", "must be a number", "abc"], id="k_s-not-a-number"),
    pytest.param(f"uavs={BIG}", ["uavs", "from 1 to"], id="uavs-huge"),
    pytest.param(f"seed={BIG}", ["seed", "must be <="], id="seed-huge"),
    pytest.param("radio.range_m=1e300", ["radio.range_m", "must be <= 1e+09"], id="range-huge"),
    pytest.param("radio.queue_s=1e300", ["radio.queue_s", "must be <= 1e+06"], id="queue-huge"),
    pytest.param("k_s=\u0660.\u0665", ["k_s", "must be a number"], id="k_s-arabic-indic-digits"),
    pytest.param("name=a/../../../esc2", ["name", "directory name"], id="name-path"),
    pytest.param("cell=5e-324", ["cell", "too small"], id="cell-tiny"),
    pytest.param("uavs=1_0", ["uavs", "must be an integer"], id="uavs-underscore"),
    pytest.param("radio.latency=" + "1" * 5000 + "ms", ["radio.latency", "cannot read"], id="latency-digits"),
])
def test_run_bad_set(tmp_path, setting, needles):
    assert_refused(tmp_path, run_args(tmp_path, "--set", setting), *needles)


ODD_TOML = {  # valid TOML (or nearly) that Python's reader or a float conversion chokes on
    "bigint-param": (f"[params]\nv = {BIG}\n", ["params.v", "an integer beyond"]),
    "bigint-count": (f"[uavs]\ncount = {BIG}\n", ["uavs.count", "an integer beyond"]),
    "bigint-option": (f'[uavs]\npolicy = "sweep"\n[policy.sweep]\ncol_min = {BIG}\n',
                      ["policy.sweep.col_min", "an integer beyond"]),
    "digits": (f"[mission]\nduration = 1{'0' * 5000}\n", ["(syntax)", "more than 4300 digits"]),
    "deep": ("x = " + "[" * 20_000 + "]" * 20_000 + "\n", ["(syntax)", "nested too deeply"]),
    # str.isdigit() holds for "²", which int() refuses; "01" and "1" would both be UAV 1
    "policy-id-superscript": ('[uavs]\ncount = 3\n[uavs.policies]\n"\u00b2" = "random"\n',
                              ["uavs.policies.", "does not exist"]),
    "policy-id-digit": ('[uavs]\ncount = 3\n[uavs.policies]\n"\u0661" = "random"\n',
                        ["uavs.policies.", "does not exist"]),
    "policy-id-zero": ('[uavs]\ncount = 3\n[uavs.policies]\n"01" = "random"\n',
                       ["uavs.policies.01", "does not exist"]),
    "latency-digits": ('[radio]\nlatency = "' + "1" * 5000 + 't"\n', ["radio.latency", "cannot read"]),
    # what the file took and the resolved scenario's reader refused, after the router had started
    "initial-far": ("[uavs]\ncount = 2\ninitial = [[1e308, 0, 0], [10, 10, 0]]\n", ["initial[0]", "1e+08"]),
    "spawn-far": ('[[events]]\nat = 5.0\nkind = "spawn"\npose = [1e300, 0, 0]\n', ["events[0].pose", "1e+08"]),
    "rect-overflow": ('[[obstacles]]\ntype = "rect"\ncenter = [-1.7e308, 1000]\nsize = [1.7e308, 10]\n',
                      ["obstacles[0].min", "finite"]),
    "name-long": (f'name = "{"n" * 300}"\n', ["name", "1 to 200 characters"]),
    "name-bytes": ('name = "' + "\U0001f681" * 200 + '"\n', ["name", "200 bytes"]),  # too long a directory name
    # the name is the default run directory's: it left the working directory
    "name-path": ('name = "x/../../../esc"\n', ["name", "directory name"]),
    "name-nul": ('name = "a\\u0000b"\n', ["name", "directory name"]),
    "cell-tiny": ("[mission]\ncell = 5e-324\n", ["cell", "too small"]),
}


@pytest.mark.parametrize("command", ["check", "run"])
@pytest.mark.parametrize("kind", ["binary", "covered", "huge", *ODD_TOML])
def test_bad_scenario_file(tmp_path, request, kind, command):
    if kind == "binary":
        path, needles = binary_toml(tmp_path), ["x.toml", "(file)", "not UTF-8"]
    elif kind in ODD_TOML:
        text, needles = ODD_TOML[kind]
        path = tmp_path / f"{kind}.toml"
        path.write_text(text)
        needles = [path.name, *needles]
    elif kind == "covered":
        path, needles = covered_toml(tmp_path), ["covered.toml", "obstacles", "cover the whole area"]
    else:
        path = request.getfixturevalue("huge_toml")
        needles = ["huge.toml", "(file)", f"limit of {MAX_FILE_BYTES}"]
    if command == "check":
        assert_refused(tmp_path, ["scenario", "check", str(path)], *needles)
    else:
        assert_refused(tmp_path, run_args(tmp_path, str(path)), *needles, problems=1)


def test_run_out_under_a_file(tmp_path):
    (tmp_path / "f").write_text("a file\n")
    args = ["run", "--out", str(tmp_path / "f" / "x"), "--duration", "10", "--no-plots", "--quiet"]
    assert_refused(tmp_path, args, "--out", "under a file")
    assert (tmp_path / "f").read_text() == "a file\n"


def test_run_out_in_proc(tmp_path):
    args = ["run", "--out", "/proc/antiflock-test", "--duration", "10", "--no-plots", "--quiet"]
    assert_refused(tmp_path, args, "--out", "/proc/antiflock-test", "cannot write")
    assert not Path("/proc/antiflock-test").exists()


@pytest.mark.parametrize("command", ["world", "agent"])
@pytest.mark.parametrize("run_id", ["a/b", "x" * 100], ids=["slash", "too-long"])
def test_bad_run_id(tmp_path, command, run_id):
    if command == "world":
        scenario = resolved_json(tmp_path, "valid")
        args = ["world", "--scenario", str(scenario), "--run-id", run_id, "--out", str(tmp_path / "out")]
    else:
        args = ["agent", "--id", "0", "--run-id", run_id, "--world-timeout", "5"]
    assert_refused(tmp_path, args, "--run-id", "must match")


ZENOH_OPTIONS = [
    pytest.param(["--cfg", "nonsense"], ["--cfg", "expected KEY:VALUE", "nonsense"], id="cfg-no-colon"),
    pytest.param(["--cfg", 'transport/link/tx/lease:"abc"'], ["--cfg", "transport/link/tx/lease"],
                 id="cfg-bad-value"),
    pytest.param(["--zenoh-config", "/nonexistent.json5"], ["--zenoh-config", "/nonexistent.json5"],
                 id="zenoh-config-missing"),
]


@pytest.mark.parametrize(("option", "needles"), ZENOH_OPTIONS)
@pytest.mark.parametrize("command", ["router", "agent", "run"])
def test_bad_zenoh_option(tmp_path, command, option, needles):
    if command == "router":  # a free port, in case the option is accepted and it listens
        args = ["router", "--listen", "tcp/127.0.0.1:0", *option]
    elif command == "agent":
        args = ["agent", "--id", "0", "--run-id", "t1", "--world-timeout", "5", *option]
    else:
        args = run_args(tmp_path, *option)
    assert_refused(tmp_path, args, *needles)


def test_secure_init_days_beyond_the_cas_lifetime(tmp_path):
    """Accepted up to 36 600 days, then refused beyond 3 650 as outliving the CA: the range says so."""
    assert_refused(tmp_path, ["secure", "init", str(tmp_path / "pki"), "--uavs", "1", "--days", "4000"],
                   "--days", "[1, 3650]")
    assert not (tmp_path / "pki").exists()


def test_agent_negative_lease(tmp_path):
    assert_refused(tmp_path, ["agent", "--id", "0", "--run-id", "t1", "--lease-ms", "-5", "--world-timeout", "5"],
                   "--lease-ms", "must be an integer in [100,")


def test_monitor_port_out_of_range(tmp_path):
    assert_refused(tmp_path, ["monitor", "--port", "70000", "--wait", "5"], "--port", "[0, 65535]")


@pytest.mark.parametrize(("change", "needles"), [
    pytest.param("k_s", ["params.k_s", "must be a number"], id="k_s-string"),
    pytest.param("unknown", ["no_such_field", "unknown field"], id="unknown-field"),
    pytest.param("nan", ["duration_s", "nan"], id="nan"),
    pytest.param("bigint", ["not JSON", "an integer beyond 64 bits"], id="bigint"),
    pytest.param("radio-bandwidth", ["radio.bandwidth_bps", "must be in"], id="radio-bandwidth-string"),
    pytest.param("radio-range", ["radio.range_m", "must be in"], id="radio-range-list"),
    pytest.param("radio-loss", ["radio.loss", "must be in [0, 1]"], id="radio-loss-bool"),
    pytest.param("radio-ticks", ["radio.latency_ticks", "must be an integer"], id="radio-ticks-bool"),
    pytest.param("name-path", ["name", "directory name"], id="name-path"),
])
def test_world_bad_resolved_scenario(tmp_path, change, needles):
    scenario = resolved_json(tmp_path, change)
    assert_refused(tmp_path, ["world", "--scenario", str(scenario), "--run-id", "t1", "--out", str(tmp_path / "out"),
                              "--wait-agents", "5"], *needles)


def test_valid_resolved_scenario_is_valid():
    """The JSON the world cases start from is itself accepted (so each case has one mistake)."""
    from antiflock_agents.runtime import read_scenario

    d = MissionSpec(duration_s=10.0).to_dict() | {"engine": "zenoh"}
    assert read_scenario(json.loads(json.dumps(d))).duration_s == 10.0


def _extremes() -> list[Any]:
    from dataclasses import fields

    from antiflock_agents.params import Params

    out = []
    for f in fields(Params):
        if f.type in ("bool", bool):
            continue
        lo, hi, lo_open = f.metadata["lo"], f.metadata["hi"], f.metadata["lo_open"]
        values = [hi] + ([] if lo is None else [lo * 1.000001 + 1e-300 if lo_open else lo])
        out += [pytest.param(f.name, v, policy, id=f"{f.name}-{v:g}-{policy}")
                for v in values for policy in ("antiflock", "sweep", "sweep-safe")]
    return out


@pytest.mark.parametrize(("name", "value", "policy"), _extremes())
def test_every_parameter_at_its_bounds_flies_or_is_refused_before_the_start(tmp_path, capsys, name, value, policy):
    """A value a parameter's own bounds allow either flies a short mission to its end or is
    refused in one line before anything starts (another bound it breaks): never a traceback,
    a numpy warning (an overflow on the way) or a run that dies part-way."""
    from deploy.cli import main

    safe = ["--set", "safe=true"] if policy.endswith("-safe") else []
    code = main(["run", "--engine", "inproc", "--uavs", "3", "--duration", "2", "--target", "0", "--no-plots",
                 "--quiet", "--policy", policy.removesuffix("-safe"), *safe, "--set", f"{name}={value!r}",
                 "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err.strip().splitlines()
    if code == 0:
        summary = json.loads((tmp_path / "out" / "summary.json").read_text())
        assert summary["complete"] and summary["end_reason"] == "duration", (name, value, summary["end_reason"])
    else:
        assert code == 2 and len(err) == 1 and err[0].startswith("antiflock run: error:"), (name, value, code, err)


def test_a_scenario_seed_may_be_as_large_as_the_resolved_reader_takes(tmp_path):
    """2**63, the largest seed the resolved scenario (and --seed) takes, loads from a file too;
    one more is refused naming the file and the seed."""
    from antiflock_agents.errors import ConfigError
    from deploy.scenario import load_scenario

    f = tmp_path / "s.toml"
    f.write_text(f"seed = {2**63}\n")
    assert load_scenario(f).spec.seed == 2**63
    f.write_text(f"seed = {2**63 + 1}\n")
    with pytest.raises(ConfigError, match=r"s\.toml: seed: must be an integer in \[0, 2\*\*63\], "
                                          r"got 9223372036854775809$"):
        load_scenario(f)


@pytest.mark.parametrize(("text", "needle"), [("0,0,1", "UAV 0 is listed twice"), ("\u0662", "comma-separated UAV ids"),
                                              ("1_0", "comma-separated UAV ids"), ("0, 1", "comma-separated UAV ids"),
                                              ("0,,1", "comma-separated UAV ids"), ("5", "does not exist")])
def test_a_hosts_uav_list_is_ascii_ids_each_once(text, needle):
    """``host --uavs``: a UAV listed twice started two agents for it (the second refused, and a
    kill then found the dead one, leaving the real agent flying); ids are ASCII digits."""
    from antiflock_agents.errors import ConfigError
    from deploy.commands import _host_uavs

    assert _host_uavs("0,2,1", 5) == [0, 2, 1] and _host_uavs("", 5) == []
    with pytest.raises(ConfigError, match=needle) as err:
        _host_uavs(text, 5)
    assert err.value.field == "--uavs"
    with pytest.raises(ConfigError, match="exceed the limit"):
        _host_uavs(",".join(map(str, range(MAX_PROCESSES + 1))), MAX_PROCESSES + 1)


@pytest.mark.parametrize("command", ["check", "run"])
def test_a_scenario_file_that_is_a_fifo_is_refused_not_waited_on(tmp_path, command):
    """Opened for reading, a FIFO waits for a writer for good (the command hung)."""
    fifo = tmp_path / "s.toml"
    os.mkfifo(fifo)
    args = ["scenario", "check", str(fifo)] if command == "check" else run_args(tmp_path, str(fifo))
    assert_refused(tmp_path, args, "s.toml", "a FIFO", problems=0 if command == "check" else 1)


def test_a_host_names_the_agents_that_did_not_end_with_the_run():
    """``antiflock host`` exited 0 whatever its agents did: an agent that refused to start or
    crashed is now named, and the host's status says so; the end of the run (0) and a kill
    the scenario asked for (SIGKILL from this supervisor) are not failures."""
    import signal
    from types import SimpleNamespace

    from deploy.commands import _failed_agents

    def child(name, rc):
        return SimpleNamespace(name=name, popen=SimpleNamespace(poll=lambda: rc))

    old_1 = child("agent-1", -signal.SIGKILL)  # replaced by a scripted restart
    kids = [child("agent-0", 0), old_1, child("agent-1", 5), child("agent-2", -signal.SIGKILL),
            child("agent-3", -signal.SIGKILL), child("agent-4", None), child("router", 1)]
    pg = SimpleNamespace(children=kids, get=lambda n: [c for c in kids if c.name == n][-1])
    sup = SimpleNamespace(actions=[("restart", 1), ("kill", 2)])
    assert _failed_agents(pg, sup) == ["agent 1 exited with status 5", "agent 3 exited with status -9"]


@pytest.mark.parametrize("command", ["router", "run"])
def test_a_zenoh_config_that_is_a_fifo_is_refused_not_waited_on(tmp_path, command):
    """Zenoh reads --zenoh-config itself: a FIFO hung the command past SIGTERM."""
    fifo = tmp_path / "z.json5"
    os.mkfifo(fifo)
    args = (["router", "--listen", "tcp/127.0.0.1:0", "--zenoh-config", str(fifo)] if command == "router"
            else run_args(tmp_path, "--zenoh-config", str(fifo)))
    assert_refused(tmp_path, args, "--zenoh-config", "not a regular file")
