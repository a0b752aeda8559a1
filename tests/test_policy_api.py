"""The public agent API: loading policies by name, path and entry point; options; custom
payloads through the radio (cap, checks, bandwidth, accounting); mixed swarms; lifecycle
hooks; the safety filter around any policy; and the conformance kit, which must catch
each broken property on a policy broken in just that way."""

from __future__ import annotations

import json
import math
import random
import re
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, ClassVar

import msgpack
import numpy as np
import pytest

from antiflock_agents.api import Context, Decision, Neighbour, Observation, Policy
from antiflock_agents.beacon import Beacon
from antiflock_agents.core import AgentCore, Pose, check_policies
from antiflock_agents.errors import ConfigError, PolicyError, ProtocolError, ScenarioError
from antiflock_agents.geometry import Grid
from antiflock_agents.mission import PAPER_OBSTACLES, Event, MissionSpec, RadioConfig
from antiflock_agents.params import Params
from antiflock_agents.policy import check_options, known_policies, load_policy
from antiflock_agents.wire import MAX_PAYLOAD_DEPTH, decode_payload, encode_payload
from deploy.cli import main
from deploy.conformance import CHECKS, check_policy
from deploy.scenario import load_scenario
from sim_world.engine import InprocEngine
from sim_world.recording import read_csv
from sim_world.world import BEACON_OVERHEAD_BYTES

HERE = "tests.test_policy_api"
SHORT = dict(duration_s=30.0, stop_coverage=None)


# --- policies used below (importable by name: tests.test_policy_api:Class) -------------------

class Straight(Policy):
    """Flies straight on; says its tick."""

    name = "straight"
    options: ClassVar[dict] = {"rate": 0.0, "talk": True, "size": 0, "label": "s"}

    def decide(self, obs: Observation) -> Decision:
        payload = ([obs.tick, "x" * self.ctx.options["size"]] if self.ctx.options["size"] else obs.tick) \
            if self.ctx.options["talk"] else None
        return Decision(w=self.ctx.options["rate"], payload=payload)


class Listener(Policy):
    """Records what its neighbours said, and when."""

    heard: list[tuple[int, int, int, object]] = []  # noqa: RUF012 (a test's shared log)
    started: list[Context] = []  # noqa: RUF012
    finished: list[str] = []  # noqa: RUF012

    def start(self, ctx: Context) -> None:
        self.ctx = ctx
        Listener.started.append(ctx)

    def decide(self, obs: Observation) -> Decision:
        for n in obs.neighbours:
            Listener.heard.append((obs.tick, n.uav, n.age_ticks, n.payload))
        return Decision(heading=0.0)

    def finish(self, reason: str) -> None:
        Listener.finished.append(reason)


class Rammer(Policy):
    """Steers at the nearest neighbour, or at the centre of the first obstacle."""

    def decide(self, obs: Observation) -> Decision:
        if obs.neighbours:
            n = min(obs.neighbours, key=lambda n: math.hypot(n.x - obs.x, n.y - obs.y))
            return Decision(target=(n.x, n.y))
        if self.ctx.obstacles:
            ob = self.ctx.obstacles[0]
            return Decision(target=(getattr(ob, "x", 0.0), getattr(ob, "y", 0.0)))
        return Decision(target=(-500.0, -500.0))  # and out of the area


class ReturnsNumber(Policy):
    def decide(self, obs: Observation) -> Decision:
        return 0.1  # type: ignore[return-value]


class NoSteering(Policy):
    def decide(self, obs: Observation) -> Decision:
        return Decision(payload=1)


class NanTurn(Policy):
    def decide(self, obs: Observation) -> Decision:
        return Decision(w=float("nan"))


class NoDecide:
    name = "nodecide"


class NeedsArg(Policy):
    def __init__(self, speed: float) -> None:
        self.speed = speed

    def decide(self, obs: Observation) -> Decision:
        return Decision(w=0.0)


class Finisher(Policy):
    """Writes a file when its run ends (its option ``dir``), or raises mid-run (``boom_at``)."""

    options: ClassVar[dict] = {"dir": "", "boom_at": -1}

    def decide(self, obs: Observation) -> Decision:
        if obs.tick == self.ctx.options["boom_at"] and self.ctx.uav == 1:
            raise KeyError("the policy's own bug")
        return Decision(w=0.05)

    def finish(self, reason: str) -> None:
        if self.ctx.options["dir"]:
            (Path(self.ctx.options["dir"]) / f"finished-{self.ctx.uav}").write_text(reason)


class Exploding(Policy):
    def decide(self, obs: Observation) -> Decision:
        raise ZeroDivisionError("the policy's own bug")


# broken, each in one property only (the conformance kit must name it)

class _Good(Policy):
    """Turns towards the area's centre: conforms."""

    def decide(self, obs: Observation) -> Decision:
        p = self.ctx.params
        return Decision(target=(p.area_w / 2, p.area_h / 2))


class UsesOsEntropy(_Good):
    def start(self, ctx: Context) -> None:
        self.ctx = ctx
        self.rng = np.random.default_rng()  # not the context's seeded stream

    def decide(self, obs: Observation) -> Decision:
        d = super().decide(obs)
        return Decision(target=d.target, payload=int(self.rng.integers(100)))


class UsesGlobalRandom(_Good):
    def decide(self, obs: Observation) -> Decision:
        d = super().decide(obs)
        return Decision(target=d.target, payload=random.random())


class UsesWallClock(_Good):
    def decide(self, obs: Observation) -> Decision:
        d = super().decide(obs)
        return Decision(target=d.target, payload=time.monotonic() > 0 and round(time.time()) % 1000)


class NeedsNeighbours(_Good):
    def decide(self, obs: Observation) -> Decision:
        if obs.tick > 5 and not obs.neighbours:
            raise IndexError("no neighbour to follow")
        return super().decide(obs)


class NeedsFreshNeighbours(_Good):
    def decide(self, obs: Observation) -> Decision:
        for n in obs.neighbours:
            if n.age_ticks > 2:
                raise ValueError("a neighbour's pose is stale")
            if n.payload is not None and not isinstance(n.payload, dict):
                raise TypeError("a payload not of our own kind")
        return Decision(target=super().decide(obs).target, payload={"k": 1})


class CannotRestart(_Good):
    def start(self, ctx: Context) -> None:
        self.ctx = ctx
        if ctx.restarted:
            raise RuntimeError("state lost")


class FliesAway(_Good):
    def decide(self, obs: Observation) -> Decision:
        if obs.x < 0 or obs.y < 0 or obs.x > self.ctx.params.area_w or obs.y > self.ctx.params.area_h:
            return Decision(w=0.0)  # once out, on and on
        return super().decide(obs)


class Chatty(_Good):
    def decide(self, obs: Observation) -> Decision:
        return Decision(target=super().decide(obs).target, payload="x" * (self.ctx.payload_cap + 1))


class Slow(_Good):
    """One decision in 40 takes 15 ms: the 99th percentile is over the 10 ms budget."""

    def decide(self, obs: Observation) -> Decision:
        if obs.tick % 40 == 0:
            deadline = time.perf_counter() + 0.015
            while time.perf_counter() < deadline:
                pass
        return super().decide(obs)


# --- loading ---------------------------------------------------------------------------------

def test_built_in_policies_load_by_name_and_by_path():
    assert load_policy("antiflock").name == "antiflock"
    assert load_policy("antiflock_agents.policy:RandomSearchPolicy") is load_policy("random")
    assert load_policy(f"{HERE}:Straight") is Straight
    assert {"antiflock", "random", "sweep"} <= set(known_policies())


@pytest.mark.parametrize("name, needle", [
    ("greedy", "unknown policy 'greedy'"),
    ("no_such_pkg.mod:Cls", "cannot import module 'no_such_pkg.mod'"),
    (f"{HERE}:Missing", "has no 'Missing'"),
    (f"{HERE}:NoDecide", "has no decide(obs) method"),
    (f"{HERE}:SHORT", "is a dict, not a class"),
    ("bad name!", "neither a built-in policy"),
    ("a.b:c d", "is not package.module:Class"),
])
def test_a_policy_that_cannot_load_is_one_clear_line(name, needle):
    with pytest.raises(ConfigError) as err:
        load_policy(name)
    assert needle in str(err.value) and "\n" not in str(err.value)


def test_an_entry_point_of_an_installed_package_names_a_policy(tmp_path, monkeypatch):
    dist = tmp_path / "myplug-1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: myplug\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text(f"[antiflock.policies]\nstraight = {HERE}:Straight\n"
                                           "broken = no_such_module_x:Thing\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    assert load_policy("straight") is Straight
    assert "straight" in known_policies()
    with pytest.raises(ConfigError, match="its entry point 'no_such_module_x:Thing' does not load"):
        load_policy("broken")


@pytest.mark.parametrize("name, needle", [
    (f"{HERE}:ReturnsNumber", "decide() returned float, not a Decision"),
    (f"{HERE}:NoSteering", "steers by none of w, heading or target"),
    (f"{HERE}:NanTurn", "Decision.w must be a finite number"),
    (f"{HERE}:Exploding", "failed its first decision: ZeroDivisionError: the policy's own bug"),
    (f"{HERE}:NeedsArg", "NeedsArg() failed (a policy is built without arguments): TypeError"),
])
def test_a_wrong_first_decision_is_found_before_the_run(name, needle, capsys):
    with pytest.raises(ConfigError) as err:
        check_policies(MissionSpec(policies=(name,)))
    assert needle in str(err.value)
    assert main(["run", "--engine", "inproc", "--policy", name, "--duration", "5", "--quiet", "--no-plots",
                 "--out", "/nonexistent/never-written"]) == 2
    err_text = capsys.readouterr().err.strip().splitlines()
    assert len(err_text) == 1 and needle in err_text[0]


def test_a_scenario_from_the_world_may_not_make_an_agent_import_a_module_of_its_choosing():
    from antiflock_agents.runtime import remote_policies

    ok = MissionSpec(uavs=2, policies=("antiflock", "sweep"))
    assert remote_policies(ok) is ok
    for spec in (MissionSpec(policies=("os:system",)),
                 MissionSpec(uavs=1, events=(Event(5.0, "spawn", policy="antigravity:X"),)),
                 MissionSpec(policies=("sweep",), policy_options={"a.b:C": {}})):
        with pytest.raises(ConfigError, match="may name only built-in policies and installed plug-ins"):
            remote_policies(spec)


def test_options_are_checked_against_the_defaults():
    assert check_options("s", Straight, {"rate": 1, "label": "q"}) == {"rate": 1.0, "talk": True, "size": 0,
                                                                         "label": "q"}
    for given, needle in (({"speed": 1}, "policy.s.speed: unknown option of policy 's' (its options: label, "
                                         "rate, size, talk)"),
                          ({"talk": 1}, "policy.s.talk: must be bool"), ({"size": 1.5}, "policy.s.size: must be int"),
                          ({"rate": "fast"}, "policy.s.rate: must be float")):
        with pytest.raises(ConfigError) as err:
            check_options("s", Straight, given)
        assert str(err.value).startswith(needle), str(err.value)
    with pytest.raises(ConfigError, match="lookahead: must be > 0"):
        check_options("sweep", load_policy("sweep"), {"lookahead": -1.0})
    # an integer no float or numpy integer holds (a TOML file may write one) is refused here,
    # not by an OverflowError in the policy's first decision
    for key in ("rate", "size"):
        with pytest.raises(ConfigError, match=rf"^policy\.s\.{key}: must be an integer within ±9223372036854775807, "
                                              r"got one of 1329 bits$"):
            check_options("s", Straight, {key: 10**400})
    assert check_options("s", Straight, {"size": -(2**63 - 1)})["size"] == -(2**63 - 1)
    for key in ("min_open", "col_min", "fly_backs"):
        with pytest.raises(ConfigError, match=rf"^policy\.sweep: {key}: must be <= 1000000, got 1000001$"):
            check_options("sweep", load_policy("sweep"), {key: 1_000_001})
    with pytest.raises(ConfigError, match=r"^policy\.sweep: fly_backs: must be >= 0, got -1$"):
        check_options("sweep", load_policy("sweep"), {"fly_backs": -1})
    # finite but huge: each overflowed a cost or a tick count in the policy, some only at a
    # later pose, in the middle of a mission
    for key, hi in (("lookahead", "100000"), ("tasks_per_uav", "10000"), ("turn_weight", "1000"),
                    ("regret", "1000"), ("forget_s", "1e+06")):
        with pytest.raises(ConfigError, match=rf"^policy\.sweep: {key}: must be <= {re.escape(hi)}, got 1e\+306$"):
            check_options("sweep", load_policy("sweep"), {key: 1e306})
    with pytest.raises(ConfigError, match=r"one of 16610 bits$"):  # no digits printed: str() of one raises
        check_options("sweep", load_policy("sweep"), {"min_open": 10**5000})


def test_a_scenario_names_policies_per_uav_with_their_options(tmp_path):
    f = tmp_path / "mixed.toml"
    f.write_text(f'[uavs]\ncount = 3\npolicy = "{HERE}:Straight"\n[uavs.policies]\n"2" = "random"\n'
                 f'[policy."{HERE}:Straight"]\nrate = 0.05\n')
    spec = load_scenario(f).spec
    assert spec.policies == (f"{HERE}:Straight", f"{HERE}:Straight", "random")
    assert spec.policy_options == {f"{HERE}:Straight": {"rate": 0.05}}
    assert MissionSpec.from_dict(spec.to_dict()).policy_options == spec.policy_options  # the resolved JSON
    eng = InprocEngine(spec)
    assert [type(a.policy).__name__ for a in eng.agents.values()] == ["Straight", "Straight", "RandomSearchPolicy"]
    assert eng.agents[0].options["rate"] == 0.05
    r = eng.run()
    assert np.allclose(r.commands[:, 0], 0.05)  # its option reached the class
    for text, key, needle in (
            (f'[uavs]\npolicy = "{HERE}:Straight"\n[policy."{HERE}:Straight"]\nrate = "x"\n',
             f"policy.{HERE}:Straight.rate", "must be float"),
            (f'[uavs]\npolicy = "{HERE}:Straight"\n[policy."{HERE}:Straight"]\nspeed = 1\n',
             f"policy.{HERE}:Straight.speed", "unknown option"),
            ('[policy.sweep]\nlookahead = 50.0\n', "policy.sweep", "options for a policy no UAV of this mission "
                                                                 "flies"),
            ('[policy]\nsweep = 3\n', "policy", "one table of options per policy")):
        f.write_text(text)
        with pytest.raises(ScenarioError) as err:
            load_scenario(f)
        assert any(k == key and needle in why for k, why in err.value.problems), err.value.problems
        assert str(err.value).startswith(f"{f}: {key}: ")


def test_a_policy_problem_names_where_the_policy_was_named(tmp_path):
    f = tmp_path / "s.toml"
    f.write_text(f'[uavs]\ncount = 2\n[uavs.policies]\n"1" = "{HERE}:NanTurn"\n')
    with pytest.raises(ScenarioError) as err:
        load_scenario(f)
    assert err.value.problems[0][0] == "uavs.policies.1"
    f.write_text(f'[[events]]\nat = 5.0\nkind = "spawn"\npolicy = "{HERE}:NoSuch"\n')
    with pytest.raises(ScenarioError) as err:
        load_scenario(f)
    assert err.value.problems[0][0] == "events[0].policy" and "has no 'NoSuch'" in err.value.problems[0][1]
    assert main(["scenario", "check", str(f)]) == 0  # checking a file imports nothing; policy check does


def test_payload_cap_is_whole_bytes():
    with pytest.raises(ConfigError, match="payload_cap: must be a whole number of bytes"):
        Params(payload_cap=0.5)
    assert Params(payload_cap=0).payload_cap == 0


def test_set_names_a_policy_option_on_the_command_line(tmp_path):
    out = tmp_path / "run"
    assert main(["run", "--engine", "inproc", "--policy", f"{HERE}:Straight", "--set",
                 f"policy.{HERE}:Straight.rate=0.07", "--duration", "4", "--quiet", "--no-plots",
                 "--out", str(out)]) == 0
    assert set(read_csv(out / "trajectory.csv")["w"]) == {0.07}
    assert main(["run", "--engine", "inproc", "--policy", f"{HERE}:Straight", "--set",
                 f"policy.{HERE}:Straight.label=123", "--duration", "2", "--quiet", "--no-plots",
                 "--out", str(tmp_path / "label")]) == 0  # a string option keeps its text
    assert main(["run", "--engine", "inproc", "--policy", f"{HERE}:Straight", "--set",
                 f"policy.{HERE}:Straight.rate=nan", "--duration", "4", "--quiet", "--no-plots",
                 "--out", str(tmp_path / "bad")]) == 2


# --- custom payloads ---------------------------------------------------------------------------

@pytest.mark.parametrize("value", [None, 0, -2**63, 2**64 - 1, 1.5, "héllo", b"\x00", [1, [2, [3]]],
                                   {"a": [1.0, None], 7: True}, [[]] * 3])
def test_payloads_round_trip(value):
    data = encode_payload(value, 512)
    assert decode_payload(data, 512) == (None if value is None else msgpack.unpackb(data, strict_map_key=False))
    assert (data == b"") == (value is None)


@pytest.mark.parametrize("data, reason", [
    (msgpack.packb("x" * 600), "payload: over the cap"),
    (msgpack.packb([1.0, float("nan")]), "payload: holds a non-finite number"),
    (msgpack.packb({"a": float("inf")}), "payload: holds a non-finite number"),
    (b"\x91" * (MAX_PAYLOAD_DEPTH + 1) + b"\xc0", f"payload: holds nested deeper than {MAX_PAYLOAD_DEPTH}"),
    (b"\x91" * 400 + b"\xc0", "payload: "),  # deep enough to trouble a recursive reader
    (msgpack.packb(msgpack.ExtType(3, b"ab")), "payload: not msgpack"),
    (msgpack.packb(1) + b"\x00", "payload: not msgpack"),  # trailing bytes
    (b"\xc1", "payload: not msgpack"),
    (msgpack.packb({(1, 2): 3}), "payload: not msgpack"),  # a list as a map key
    (msgpack.packb({1.5: 3}), "payload: holds a map key that is not a string or an integer"),
])
def test_bad_payloads_are_refused_by_reason(data, reason):
    with pytest.raises(ProtocolError) as err:
        decode_payload(data, 512)
    assert err.value.reason.startswith(reason)


def test_a_payload_the_policy_cannot_send_is_refused_and_counted():
    p, g = Params(), Grid.from_params(Params())
    for options, reason in (({"size": 600}, "own payload: over the cap"),):
        core = AgentCore(0, p, g, (), f"{HERE}:Straight", options=options)
        _, b = core.step(0, Pose(500.0, 500.0, 0.0))
        assert b.payload == b"" and core.stats.payloads_refused == 1
        assert core.stats.rejected_reasons == {reason: 1}
    core = AgentCore(0, p.replace(payload_cap=2000), g, (), f"{HERE}:Straight", options={"size": 600})
    _, b = core.step(0, Pose(500.0, 500.0, 0.0))
    assert len(b.payload) > 600 and core.stats.payloads_refused == 0  # the cap is the mission's parameter
    s = InprocEngine(MissionSpec(uavs=2, policies=(f"{HERE}:Straight", "antiflock"),
                                 policy_options={f"{HERE}:Straight": {"size": 600}}, **SHORT)).run().summary
    assert s["payloads_refused"] == s["ticks"]  # one refused every tick, by UAV 0, and in the summary


def test_a_received_bad_payload_reaches_the_policy_as_none_and_is_counted():
    p, g = Params(), Grid.from_params(Params())
    sender = AgentCore(1, p, g, (), f"{HERE}:Straight")
    _, good = sender.step(0, Pose(900.0, 900.0, 0.0))
    me = AgentCore(0, p, g, (), f"{HERE}:Listener")
    Listener.heard.clear()
    bad = Beacon(**{f: getattr(good, f) for f in good.__dataclass_fields__} | {"payload": msgpack.packb(
        [float("nan")])})
    me.step(1, Pose(1000.0, 1000.0, 0.0), [bad])
    assert Listener.heard == [(1, 1, 1, None)]
    assert me.stats.rejected_reasons == {"payload: holds a non-finite number": 1}
    assert me.stats.beacons_heard == 1  # its pose and map are still taken


def test_payloads_travel_with_their_beacon_through_latency_and_loss():
    """What a neighbour said arrives with the pose it said it with: the payload (the sender's
    tick) equals the tick it was sent at, under a 3-tick latency and 30 % loss."""
    Listener.heard.clear()
    spec = MissionSpec(uavs=2, policies=(f"{HERE}:Listener", f"{HERE}:Straight"),
                       initial=((900.0, 1000.0, 0.0), (1100.0, 1000.0, math.pi / 2)),
                       radio=RadioConfig(latency_ticks=3, loss=0.3), **SHORT)
    InprocEngine(spec).run()
    heard = [h for h in Listener.heard if h[1] == 1]
    assert len(heard) > 50
    assert all(payload == tick - age for tick, _, age, payload in heard)
    assert {age for *_, age, _ in heard} >= {3, 4}  # late, and later still after a loss


def test_payload_bytes_count_against_bandwidth_and_in_bytes_per_uav_s():
    def run(size: int, bandwidth: float | None) -> tuple[dict, list]:
        Listener.heard.clear()
        spec = MissionSpec(uavs=2, policies=(f"{HERE}:Listener", f"{HERE}:Straight"),
                           policy_options={f"{HERE}:Straight": {"size": size}},
                           initial=((900.0, 1000.0, 0.0), (1100.0, 1000.0, math.pi / 2)),
                           radio=RadioConfig(bandwidth_bps=bandwidth), **SHORT)
        r = InprocEngine(spec).run()
        return r.summary, [age for _, j, age, _ in Listener.heard if j == 1]

    quiet, _ = run(0, None)
    loud, _ = run(400, None)
    ticks = quiet["ticks"]
    extra = len(encode_payload([0, "x" * 400], 512)) - len(encode_payload(0, 512))
    # every tick, UAV 1's beacon is `extra` bytes longer, within a byte for the tick's own digits
    per_uav_s = loud["bytes_per_uav_s"] - quiet["bytes_per_uav_s"]
    assert per_uav_s == pytest.approx(extra * ticks / 2 / quiet["sim_time_s"], rel=0.02)
    _, fast = run(0, 6000.0)
    _, slow = run(400, 6000.0)
    assert np.mean(slow) > np.mean(fast) + 1  # a longer beacon waits longer for the channel
    assert BEACON_OVERHEAD_BYTES > 0


def test_a_mixed_swarm_flies_each_uav_its_own_policy_identically_twice():
    policies = ("antiflock", "random", "sweep", f"{HERE}:Straight", f"{HERE}:Listener")
    spec = MissionSpec(uavs=5, seed=4, policies=policies, **SHORT)
    a, b = InprocEngine(spec).run(), InprocEngine(spec).run()
    assert [a.agents[i].policy_name for i in range(5)] == list(policies)
    assert np.array_equal(a.trajectory, b.trajectory)


def test_lifecycle_hooks_start_restart_and_finish():
    Listener.started.clear()
    Listener.finished.clear()
    spec = MissionSpec(uavs=2, seed=3, policies=(f"{HERE}:Listener",), events=(Event(10.0, "restart", 1),),
                       **SHORT)
    InprocEngine(spec).run()
    started = sorted((c.uav, c.tick, c.restarted) for c in Listener.started)
    assert started == [(0, 0, False), (1, 0, False), (1, 50, True)]
    assert all(c.swarm == 2 and c.options == {} for c in Listener.started)
    assert Listener.finished == ["duration", "duration"]  # the live cores at the end


def test_the_observation_s_map_is_read_only():
    class Scribbler(Policy):
        def decide(self, obs: Observation) -> Decision:
            obs.coverage[0] = 99
            return Decision(w=0.0)

    class Unlocker(Policy):
        def decide(self, obs: Observation) -> Decision:
            obs.coverage.flags.writeable = True
            return Decision(w=0.0)

    for cls, needle in ((Scribbler, "read-only"), (Unlocker, "cannot set WRITEABLE flag")):
        core = AgentCore(0, Params(), Grid.from_params(Params()), (), cls)
        with pytest.raises(ValueError, match=needle):
            core.step(0, Pose(500.0, 500.0, 0.0))


def test_numpy_numbers_are_numbers_and_bounds_are_the_wire_s():
    import numpy as np

    class Numpy(Policy):
        def decide(self, obs: Observation) -> Decision:
            g = self.ctx.grid
            cell = np.argmin(g.cx + g.cy)
            return Decision(target=(g.cx[cell], g.cy[cell]), payload=[cell, np.float32(0.5), {"n": np.int8(3)}])

    p, g = Params(), Grid.from_params(Params())
    core = AgentCore(0, p, g, (), Numpy)
    cmd, b = core.step(0, Pose(500.0, 500.0, 0.0))
    assert (cmd.target_x, cmd.target_y) == (12.5, 12.5)
    assert decode_payload(b.payload, 512) == [0, 0.5, {"n": 3}] and core.stats.payloads_refused == 0
    for decision, needle in ((Decision(target=(2e9, 0.0)), "within ±1e+09 m"),
                             (Decision(w=10**400), "Decision.w must be a finite number"),
                             (Decision(w=True), "Decision.w must be a finite number"),
                             (Decision(heading="north"), "Decision.heading must be a finite number"),
                             (Decision(target=(1.0,)), "Decision.target must be a pair")):
        class Odd(Policy):
            def decide(self, obs: Observation, d: Decision = decision) -> Decision:
                return d

        with pytest.raises(PolicyError, match=needle.replace("(", r"\(").replace("+", r"\+")):
            AgentCore(0, p, g, (), Odd).step(0, Pose(500.0, 500.0, 0.0))


@pytest.mark.parametrize("value, reason", [
    (2**70, "own payload: holds an integer outside msgpack's 64 bits"),
    ({2**70: 1}, "own payload: holds an integer outside msgpack's 64 bits"),
    ("\ud800", "own payload: holds a string that is not valid Unicode"),
    (object(), "own payload: holds an unsupported type"),
    ({"a": {1.5}}, "own payload: holds an unsupported type"),
])
def test_a_payload_that_cannot_be_encoded_is_refused_not_a_crash(value, reason):
    class Sends(Policy):
        def decide(self, obs: Observation) -> Decision:
            return Decision(w=0.0, payload=value)

    core = AgentCore(0, Params(), Grid.from_params(Params()), (), Sends)
    _, b = core.step(0, Pose(500.0, 500.0, 0.0))
    assert b.payload == b"" and core.stats.rejected_reasons == {reason: 1}


# --- the safety filter wraps any policy -------------------------------------------------------

@pytest.mark.parametrize("safe", [True, False])
def test_a_plug_in_that_rams_gets_the_safety_guarantee_with_safe_true(safe):
    p = Params(safe=safe)
    spec = MissionSpec(params=p, uavs=4, seed=2, policies=(f"{HERE}:Rammer",), obstacles=PAPER_OBSTACLES,
                       duration_s=120.0, stop_coverage=None)
    s = InprocEngine(spec).run().summary
    if safe:
        assert s["separation_violations"] == 0 and s["obstacle_intrusions"] == 0 and s["out_of_area_s"] == 0.0
    else:  # the same policy without the filter: the guarantee is the filter's
        assert s["separation_violations"] > 0 or s["obstacle_intrusions"] > 0 or s["out_of_area_s"] > 0


@pytest.mark.parametrize("seed", [1, pytest.param(2, marks=pytest.mark.long), pytest.param(3, marks=pytest.mark.long)])
def test_the_sweep_policy_keeps_the_safety_guarantees(seed):
    spec = MissionSpec(params=Params(safe=True), uavs=10, seed=seed, policies=("sweep",), obstacles=PAPER_OBSTACLES,
                       duration_s=150.0, stop_coverage=None, radio=RadioConfig(latency_ticks=2))
    s = InprocEngine(spec).run().summary
    assert s["separation_violations"] == 0 and s["obstacle_intrusions"] == 0 and s["out_of_area_s"] == 0.0
    assert s["coverage_final"] > 0.5


# --- the conformance kit ----------------------------------------------------------------------

@pytest.mark.parametrize("name", ["antiflock", "random", "sweep"])
def test_the_built_in_policies_conform(name):
    report = check_policy(name)
    assert report.ok, report.format()
    assert [r.name for r in report.results] == list(CHECKS)


@pytest.mark.parametrize("cls, broken", [
    ("ReturnsNumber", "first decision"),
    ("UsesOsEntropy", "deterministic for a seed"),
    ("UsesGlobalRandom", "no wall clock or global random state"),
    ("UsesWallClock", "no wall clock or global random state"),
    ("NeedsNeighbours", "no neighbours"),
    ("NeedsFreshNeighbours", "stale and silent neighbours"),
    ("CannotRestart", "restart from an empty map"),
    ("FliesAway", "a UAV at the area's edge"),
    ("Chatty", "payload within the cap"),
    ("Slow", "decision time"),
])
def test_each_check_fails_on_a_policy_broken_that_way(cls, broken):
    report = check_policy(f"{HERE}:{cls}")
    assert not report.ok
    assert broken in report.failed, report.format()
    if cls not in ("UsesOsEntropy", "UsesWallClock", "NeedsNeighbours"):  # these break more than one property
        assert report.failed == [broken], report.format()


def test_the_policy_they_were_broken_from_conforms():
    assert check_policy(f"{HERE}:_Good").ok


def test_policy_check_command_exits_non_zero_on_failure(capsys):
    assert main(["policy", "check", f"{HERE}:_Good"]) == 0
    assert "conforms" in capsys.readouterr().out
    assert main(["policy", "check", f"{HERE}:Chatty"]) == 1
    out = capsys.readouterr().out
    assert "FAIL  payload within the cap" in out
    assert main(["policy", "check", "no_such.mod:X"]) == 1
    assert "cannot import module" in capsys.readouterr().out


def test_neighbour_is_what_the_safety_filter_reads():
    n = Neighbour(1, 1.0, 2.0, 0.5, 3, 0.1, 1, {"a": 1})
    assert (n.x, n.y, n.phi, n.age_ticks, n.w, n.side) == (1.0, 2.0, 0.5, 3, 0.1, 1)


def test_a_policy_error_mid_run_names_the_policy():
    class Later(Policy):
        def decide(self, obs: Observation) -> Decision:
            return Decision(w=0.0) if obs.tick < 3 else None  # type: ignore[return-value]

    core = AgentCore(0, Params(), Grid.from_params(Params()), (), Later)
    for k in range(3):
        core.step(k, Pose(500.0, 500.0, 0.0))
    with pytest.raises(PolicyError, match="policy 'Later': decide\\(\\) returned NoneType, not a Decision"):
        core.step(3, Pose(500.0, 500.0, 0.0))


@pytest.mark.integration
@pytest.mark.parametrize("engine", ["inproc", "zenoh"])
def test_finish_is_called_and_a_policy_error_mid_run_ends_the_run_honestly(tmp_path, engine):
    """Both engines call ``finish`` with the run's end reason; a policy that raises mid-run
    loses its UAV (the distributed agent exits 6 with one line) and the run is not complete."""
    def run(name: str, **options: object) -> tuple[subprocess.CompletedProcess[str], dict]:
        f = tmp_path / f"{name}.toml"
        f.write_text(f'seed = 2\n[mission]\nduration = 6.0\nstop_coverage = false\n[uavs]\ncount = 2\n'
                     f'policy = "{HERE}:Finisher"\n[policy."{HERE}:Finisher"]\n'
                     + "".join(f"{k} = {json.dumps(v)}\n" for k, v in options.items()))
        out = tmp_path / name
        proc = subprocess.run([sys.executable, "-m", "deploy.cli", "run", str(f), "--engine", engine, "--out",
                               str(out), "--quiet", "--no-plots"], capture_output=True, text=True, timeout=120)
        return proc, json.loads((out / "summary.json").read_text())

    marks = tmp_path / "marks"
    marks.mkdir()
    proc, s = run("clean", dir=str(marks))
    assert proc.returncode == 0 and s["complete"], proc.stderr
    assert sorted(p.name for p in marks.iterdir()) == ["finished-0", "finished-1"]
    assert (marks / "finished-0").read_text() == "duration"
    proc, s = run("boom", boom_at=10)
    assert proc.returncode == 3 and not s["complete"], proc.stderr
    lost = s["unscripted_losses"]
    assert [x["uav"] for x in lost] == [1]
    if engine == "inproc":
        assert lost[0]["tick"] == 10 and "raised KeyError" in lost[0]["reason"]
    else:
        assert s["agent_exit_codes"]["agent-1"] == 6 and s["agent_exit_codes"]["agent-0"] == 0
        log = (tmp_path / "boom" / "logs" / "agent-1.log").read_text()
        assert "stopped at tick 10: policy 'tests.test_policy_api:Finisher' raised KeyError" in log
        assert "Traceback" not in log


def test_sweep_keeps_a_bounded_table_whatever_its_neighbours_claim():
    """A neighbour announcing ever new UAV ids in its payload cannot grow sweep's table of
    the others (and with it the cost of its auction) without bound."""
    import numpy as np

    from antiflock_agents.sweep import _ENTRY, _TAG

    p, g = Params(), Grid.from_params(Params())
    core = AgentCore(0, p, g, (), "sweep", swarm=5)
    for k in range(60):
        rows = np.zeros(30, dtype=_ENTRY)
        rows["id"] = np.arange(100 + 30 * k, 130 + 30 * k)
        rows["task"] = -1
        fake = Beacon(1, k, 1000.0, 1000.0, 0.0, k + 1, k == 0, (), b"\x01" + msgpack.packb([80, 80, [], [], []]),
                      0.0, 0, encode_payload([_TAG, rows.tobytes()], 512))
        core.step(k + 1, Pose(900.0, 1000.0, 0.0), [fake])
    assert len(core.policy.known) == 4 * 5 + 64  # it filled up to the bound, and no further


def _lone_sweep(**options: Any) -> tuple[Any, Grid, np.ndarray]:
    """A lane sweep started alone on the paper's grid with these options, its grid, and a map
    covered everywhere (the caller opens cells)."""
    from antiflock_agents.sweep import SweepPolicy

    p = Params()
    g = Grid.from_params(p)
    pol = SweepPolicy()
    pol.start(Context(0, p, g, (), np.random.default_rng(1), dict(SweepPolicy.options, **options), swarm=1))
    return pol, g, np.ones(g.size, dtype=np.uint32)


def _sweep_choice(col_min: int, block: bool, sliver_rows: int = 2, block_claimed: bool = False) -> int:
    """The lane sweep picks from its own map: covered everywhere but a sliver of
    ``sliver_rows`` cells along the top of lane 0, where it is, and (``block``) a wide open
    patch in the last lane (``block_claimed``: two other UAVs sweep it, one from each end)."""
    from antiflock_agents.sweep import _Known

    pol, g, cov = _lone_sweep(col_min=col_min)
    grid2d = cov.reshape(g.ny, g.nx)
    grid2d[11 - sliver_rows:11, 4:30] = 0  # rows up to 10 (y < 275 m) lie in lane 0 (y < 285.7 m)
    if block:
        grid2d[72:78, 50:70] = 0  # lane 6 (y > 1714 m)
    if block_claimed:
        pol.known = {1: _Known(0, 1300.0, 1857.0, 0.0, 6, 1, True, 0.0),
                     2: _Known(0, 1700.0, 1857.0, math.pi, 6, -1, True, 0.0)}
    pol.decide(Observation(0, 0.0, 100.0, 150.0, 0.0, (), cov))
    assert pol.task is not None, "it loitered with open cells left"
    return pol.task // pol.k


def test_sweep_leaves_slivers_for_the_end_only_when_told_to():
    from antiflock_agents.sweep import SweepPolicy

    assert SweepPolicy.options["col_min"] == 3
    assert _sweep_choice(1, block=True) == 0  # col_min 1: the nearest open cells, however few per column
    assert _sweep_choice(3, block=True) == 6  # col_min 3: the wide patch first, the sliver waits
    assert _sweep_choice(3, block=False) == 0  # ... and is swept once nothing wider is open
    assert _sweep_choice(3, block=True, sliver_rows=3) == 0  # three open cells in a column: not a sliver
    # the wide patch swept from both ends by two others: the sliver now, not a loiter
    assert _sweep_choice(3, block=True, block_claimed=True) == 0

    with pytest.raises(ValueError, match="col_min: must be >= 1, got 0"):
        SweepPolicy.validate_options(dict(SweepPolicy.options, col_min=0))


_ONE_TASK = (slice(0, 11), slice(4, 24))  # the fixtures' one open task: lane 0 (y < 285.7 m), x 100…600 m


def _sweep_target(x: float, y: float, phi: float, direction: int) -> tuple[float, float, float]:
    """Where the lane sweep aims when it holds the one open task (lane 0, open from x = 100 to
    600 m) in ``direction`` and is at (x, y) heading ``phi``, not sweeping: (target x, target
    y, the task's start along the lane)."""
    pol, g, cov = _lone_sweep()
    cov.reshape(g.ny, g.nx)[_ONE_TASK] = 0
    pol.task, pol.direction, pol.sweeping = 0, direction, False
    d = pol.decide(Observation(0, 0.0, x, y, phi, (), cov))
    assert pol.task == 0 and pol.direction == direction and not pol.sweeping and d.target is not None
    cols = np.asarray(g.cx).reshape(g.ny, g.nx)[0, _ONE_TASK[1]]
    first = float(cols.min() if direction > 0 else cols.max())
    return d.target[0], d.target[1], pol._start_point(0, first, direction)


@pytest.mark.parametrize("direction", [1, -1])
def test_sweep_past_a_task_s_start_flies_back_to_it_rather_than_on(direction):
    """A UAV beside its task's lane but past the task's start (or past its end), facing the
    sweep's direction, aims at a point before the start. Aiming a look-ahead beyond its own
    position along the lane, as it did, a UAV past the task's end flew on along the lane,
    away from the task, with a target that moved with it; one beside the lane mid-task joined
    it further on and left the cells before. (This checks the target at one moment, not the
    flight: docs/policies/tuning.md has the cycle the rule can fly.)"""
    lane_y = 2000.0 / 7 / 2
    phi = 0.0 if direction > 0 else math.pi
    for x in ((400.0, 900.0, 1950.0) if direction > 0 else (300.0, 50.0)):  # mid-task, past its end
        tx, ty, start = _sweep_target(x, lane_y + 120.0, phi, direction)
        assert (tx - start) * direction < 0, (x, tx, start)  # before the start: back, not on
        assert (tx - x) * direction < 0 and ty == pytest.approx(lane_y)
    # before the start, it joins the lane ahead of itself as before
    x0 = 0.0 if direction > 0 else 700.0
    tx, _, start = _sweep_target(x0, lane_y + 120.0, phi, direction)
    assert (tx - x0) * direction > 0 and (tx - start) * direction > 0


def _fly_lone_sweep(x: float, y: float, phi: float, *, sensing: bool, ticks: int, **options: Any) -> int | None:
    """Fly the lane sweep alone, in closed loop (the world's kinematics and the framework's
    control law), from (x, y, φ) with the one open task of ``_sweep_target``; returns the
    tick at which it starts sweeping (``sensing`` off: the map never changes) or at which
    the task's cells are all sensed (``sensing`` on), None if not within ``ticks``."""
    from antiflock_agents.api import steer
    from sim_world.kinematics import step_unicycle

    pol, g, cov = _lone_sweep(**options)
    p = Params()
    task_cells = cov.reshape(g.ny, g.nx)[_ONE_TASK]
    task_cells[:] = 0
    X, Y, F = np.array([x]), np.array([y]), np.array([phi])
    for k in range(ticks):
        if sensing:
            cov[g.disk_indices(float(X[0]), float(Y[0]), p.Rs)] = k + 1
            if not (task_cells == 0).any():
                return k
        d = pol.decide(Observation(k, k * p.T, float(X[0]), float(Y[0]), float(F[0]), (), cov))
        if pol.sweeping and not sensing:
            return k
        assert d.heading is not None
        X, Y, F = step_unicycle(X, Y, F, np.array([steer(p, float(F[0]), d.heading)]), p.v, p.T, p.w_max)
    return None


# poses from which the unbounded flight back to the task's start circles it for good when
# nothing is sensed (it passes the start too far off the lane, turns, and passes it again),
# beside poses before, beside and past the task (the second of those circles too)
_CIRCLING = [(0.0, 0.0, 0.0), (0.0, 0.0, -math.pi / 4), (0.0, 0.0, -math.pi / 2)]
_OTHERS = [(600.0, 450.0, math.pi), (400.0, 260.0, 0.0), (1000.0, 143.0, 0.0), (200.0, 900.0, -math.pi / 2)]


@pytest.mark.parametrize("pose", _CIRCLING + _OTHERS)
def test_sweep_flying_back_to_a_start_it_passed_is_bounded(pose):
    """However it comes to its task, a UAV starts sweeping it — after at most ``fly_backs``
    flights back to the start — and, sensing as it flies, covers it. With the flight back
    unbounded (``fly_backs`` huge) the circling poses never start sweeping in 400 s. (With
    sensing the circle ends after one pass, bound or not: that half checks the flight's
    outcome, not the bound.)"""
    assert _fly_lone_sweep(*pose, sensing=False, ticks=2000) is not None, pose
    assert _fly_lone_sweep(*pose, sensing=True, ticks=2000) is not None, pose
    if pose in _CIRCLING:
        assert _fly_lone_sweep(*pose, sensing=False, ticks=2000, fly_backs=1_000_000) is None, pose
