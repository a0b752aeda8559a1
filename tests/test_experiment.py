"""Experiments: the grid expands, bad files are rejected, an interrupted run resumes."""

from __future__ import annotations

import csv
import json
import re
import textwrap
from pathlib import Path

import pytest

from antiflock_agents.api import Decision, Observation, Policy
from deploy.cli import main
from deploy.experiment import load_experiment, run_jobs
from deploy.scenario import ScenarioError

SCEN = Path(__file__).parent.parent / "deploy" / "scenarios" / "paper-baseline.toml"


def exp_file(tmp_path: Path, body: str) -> Path:
    p = tmp_path / "exp.toml"
    p.write_text(textwrap.dedent(body).replace("SCEN", str(SCEN)))
    return p


def test_grid_expands_scenarios_values_and_seeds(tmp_path):
    e = load_experiment(exp_file(tmp_path, """
        name = "sweep"
        seeds = [1, 2]
        scenarios = ["SCEN"]
        [grid]
        "params.k_s" = [0.3, 0.7]
        uavs = [3, 4, 5]
    """))
    assert len(e.jobs) == 2 * 3 * 2 and e.workers == 2
    assert len({j.run_id for j in e.jobs}) == len(e.jobs)
    assert {j.group for j in e.jobs} == {f"paper-baseline__params.k_s={k}__uavs={n}" for k in (0.3, 0.7)
                                          for n in (3, 4, 5)}


@pytest.mark.parametrize(("body", "key"), [
    ('scenarios = ["SCEN"]\nseeds = 0\n', "seeds"),
    ('scenarios = []\n', "scenarios"),
    ('scenarios = ["SCEN"]\nengine = "warp"\n', "engine"),
    ('scenarios = ["SCEN"]\n[grid]\ncolour = [1]\n', "grid.colour"),
    ('scenarios = ["SCEN"]\nfoo = 1\n', "foo"),
    ('scenarios = ["SCEN"]\n[grid]\n"params.k_s" = [-1.0]\n', "grid (paper-baseline__params.k_s=-1.0)"),
    ('scenarios = ["SCEN"]\nname = "../../escaped"\n', "name"),  # it names the output directory
    ('scenarios = ["SCEN"]\nname = ".."\n', "name"),
    ('scenarios = ["SCEN"]\n[grid]\nuavs = [3, 3]\n', "grid.uavs"),  # one run directory for two runs
    ('scenarios = ["SCEN"]\n[grid]\nuavs = [3, 3.0]\n', "grid.uavs"),  # one mission, two groups
    ('scenarios = ["SCEN"]\nseeds = [1, 2, 1]\n', "seeds"),
    ('scenarios = ["SCEN", "SCEN"]\n', "scenarios"),
    ('scenarios = ["SCEN"]\n[grid]\nname = ["a b", "a_b"]\n', "grid"),  # one directory name after clean-up
    ('scenarios = ["SCEN"]\nseeds = 1000\n[grid]\nuavs = ' + str(list(range(1, 301))) + '\n'
     '"params.k_s" = ' + str([0.01 * i for i in range(1, 101)]) + '\n', "grid"),  # 3·10⁷ runs
])
def test_bad_experiment_files_name_the_key(tmp_path, body, key):
    with pytest.raises(ScenarioError) as ei:
        load_experiment(exp_file(tmp_path, body))
    assert key in [k for k, _ in ei.value.problems], ei.value.problems


def test_interrupted_experiment_resumes_keeping_finished_runs(tmp_path):
    e = load_experiment(exp_file(tmp_path, """
        seeds = 2
        scenarios = ["SCEN"]
        workers = 1
        [grid]
        duration = [10.0, 12.0]
    """))
    root = tmp_path / "out"
    run_jobs(e.jobs[:2], root, 1)  # "interrupted" after two runs
    first = {j.run_id: (root / "runs" / j.run_id / "summary.json").stat().st_mtime_ns for j in e.jobs[:2]}
    # a third run died midway: its summary says it is not complete
    broken = root / "runs" / e.jobs[2].run_id
    broken.mkdir(parents=True)
    (broken / "summary.json").write_text(json.dumps({"complete": False}))
    rows = run_jobs(e.jobs, root, 1)
    assert len(rows) == 4
    for rid, mtime in first.items():  # kept, not run again
        assert (root / "runs" / rid / "summary.json").stat().st_mtime_ns == mtime
    assert json.loads((broken / "summary.json").read_text())["complete"] is True  # re-run
    assert sorted(r["ticks"] for r in rows) == [51, 51, 61, 61]


def test_experiment_cli_writes_csv_and_plot(tmp_path, capsys):
    p = exp_file(tmp_path, """
        seeds = 2
        scenarios = ["SCEN"]
        coverage_at = [5.0]
        [grid]
        duration = [8.0]
        "params.k_s" = [0.4, 0.6]
    """)
    out = tmp_path / "exp"
    assert main(["experiment", str(p), "--out", str(out), "--workers", "2"]) == 0
    lines = (out / "results.csv").read_text().splitlines()
    assert len(lines) == 5 and "ac_5s" in lines[0] and "engine" in lines[0]
    assert (out / "coverage.png").stat().st_size > 0
    assert "reached 99 %" in capsys.readouterr().err


def test_mean_ci_is_students_t():
    from deploy.policy_study import lower_bound, mean_ci

    assert mean_ci([]) is None
    m, h = mean_ci([1.0])
    assert m == 1.0 and h == float("inf")
    m, h = mean_ci([1.0, 2.0, 3.0, 4.0])  # s = 1.291, t(3) = 3.182
    assert m == 2.5 and abs(h - 3.182 * 1.2909944 / 2) < 1e-4
    from antiflock_agents.params import Params

    assert abs(lower_bound(Params(), 5) - 4e6 / (5 * 300 * 18)) < 1e-9


def test_the_policies_study_writes_its_report(tmp_path):
    from deploy.policy_study import policies_report

    report = policies_report(tmp_path, seeds=2, workers=1, sizes=(3,), distributed=False, duration_s=60.0)
    text = report.read_text()
    for row in ("| antiflock | ideal |", "| random | degraded |", "| sweep, safe = true | ideal |"):
        assert row in text
    assert len((tmp_path / "results.csv").read_text().splitlines()) == 1 + 7 * 2
    assert (tmp_path / "figures" / "t99_over_lb.png").stat().st_size > 1000
    assert "Welch's t-test" in text and "95 % confidence interval" in text
    # 60 s is too short for 99 %: no cell has an interval, and no comparison can be made
    assert "| antiflock | ideal | — (0/2) |" in text and "sweep against antiflock —; against random —." in text


def _interval(text: str) -> re.Pattern[str]:
    """``text`` with MEAN for a mean ± half-width, INT for one in whole numbers."""
    return re.compile(text.replace("MEAN", r"\d+\.\d+ ± \d+\.\d+").replace("INT", r"\d+ ± \d+"))


def test_the_paper_report_gives_intervals_counts_and_welch_comparisons(tmp_path):
    from deploy.paper import paper_report

    report = paper_report(tmp_path, seeds=2, table1_runs=3, workers=2, distributed=False, sizes=(2, 5),
                          duration_s=40.0, obstacles_s=40.0, failure_times=(10.0, 20.0))
    text = report.read_text()
    assert "Welch's t-test" in text and "95 % confidence interval" in text
    assert _interval(r"\| Table 1: out-of-area time without boundary processing \| 77.55 s \| MEAN s \(n = 3\); "
                     r"77.55 s (inside|outside) our interval \|").search(text), text
    assert _interval(r"\| Table 1: with boundary processing \| 12.16 s \| MEAN s \(n = 3\)").search(text)
    assert re.search(r"with − without: [+−]\d+\.\d+ s, p = [\d.e-]+: (beyond|within) the noise", text)
    assert _interval(r"AC at 40 s with three obstacles \| 95.36 % \| MEAN % \(n = 2\)").search(text)
    # per swarm size: 40 s reach no 99 % — no t99 —, but coverage and out-of-area have intervals
    assert _interval(r"\| 5 \| 0/2 \| — \| — \| — \| MEAN \| MEAN \|").search(text), text
    assert len((tmp_path / "results.csv").read_text().splitlines()) == 1 + 2 * 2 + 2 + 1 + 3 + 2 + 1
    for f in ("fig2_coverage_vs_n", "fig3_instantaneous_vs_n", "fig4_task_time_vs_n", "fig9_failure_maps"):
        assert (tmp_path / "figures" / f"{f}.png").stat().st_size > 1000


def _small(area: float, uavs: int):
    """A mission small enough that 99 % is reached within a second of wall time."""
    from dataclasses import replace

    from antiflock_agents.mission import MissionSpec
    from antiflock_agents.params import Params

    return replace(MissionSpec(), uavs=uavs, params=Params(area_w=area, area_h=area))


def test_the_comms_impairments_change_only_what_they_name():
    from deploy.comms_study import impairments

    base = _small(500.0, 5)
    imps = {i.name: i for i in impairments(base, losses=(0.5,), latencies_s=(2.0,), bandwidths_bps=(1000.0,),
                                            edges=(0.75,), partitions_s=(60.0,), partition_at=30.0)}
    assert list(imps) == ["loss", "latency", "bandwidth", "distance loss", "partition"]
    ideal = base.radio
    for name in ("loss", "latency", "bandwidth", "distance loss"):  # the radio, nothing else
        spec = imps[name].points[0].spec
        assert _replace(spec, radio=ideal) == base and spec.radio != ideal, name
    assert imps["loss"].points[0].spec.radio == _replace(ideal, loss=0.5)
    assert imps["latency"].points[0].spec.radio == _replace(ideal, latency="constant", latency_ms=2000.0)
    assert imps["bandwidth"].points[0].spec.radio == _replace(ideal, bandwidth_bps=1000.0)
    assert imps["distance loss"].points[0].spec.radio == _replace(ideal, loss_edge=0.75)
    part = imps["partition"].points[0].spec
    assert _replace(part, events=()) == base and [(e.at, e.kind, e.groups) for e in part.events] == [
        (30.0, "partition", ((0, 1), (2, 3, 4))), (90.0, "heal", ())]
    with pytest.raises(ValueError, match="longer than one tick"):
        impairments(base, latencies_s=(0.2,))
    with pytest.raises(ValueError, match="ideal radio"):
        impairments(_replace(base, radio=_replace(ideal, loss=0.1)))
    # a latency is shown as flown: rounded up to whole ticks (0.5 s: 3 ticks)
    assert [(p.x, p.tick) for p in impairments(base, latencies_s=(0.5, 1.0))[1].points] == [(0.6, "0.6"),
                                                                                            (1.0, "1")]


def _ts(pol, key, by, label):
    return [float(by[(f"{pol}/{label}", k)][key]) for k in (1, 2) if by[(f"{pol}/{label}", k)][key]]


def _replace(obj, **kw):
    from dataclasses import replace

    return replace(obj, **kw)


def test_the_comms_report_measures_every_impairment_for_both_policies_against_the_ideal_radio(tmp_path):
    from deploy.comms_study import comms_report
    from deploy.stats import fmt_ci, welch

    report = comms_report(tmp_path, seeds=2, workers=2, distributed=False, duration_s=120.0,
                          base=_small(500.0, 2), losses=(0.9,), latencies_s=(2.0,), bandwidths_bps=(500.0,),
                          edges=(1.0,), partitions_s=(40.0,), partition_at=10.0)
    text = report.read_text()
    assert "2 UAVs, a 500 m × 500 m area" in text and "2 seeds per point" in text and "Welch's t-test" in text
    rows = list(csv.DictReader((tmp_path / "results.csv").read_text().splitlines()))
    assert len(rows) == 6 * 2 * 2 and {r["status"] for r in rows} == {"ok"}
    by = {(r["group"], int(r["seed"])): r for r in rows}
    for section in ("Loss", "Latency", "Bandwidth", "Distance loss", "Partition"):
        assert f"\n## {section}\n" in text
    num = r"\d+\.\d+(?: ± \d+\.\d+)?"
    for pol in ("faithful", "safe"):
        assert re.search(rf"\| ideal \| {pol} \| \d/2 \| ({num}|—) \| {num} \| {num} \| {num} / {num} \| {num} \| "
                         rf"{num} \| {num} \| \d+(?: ± \d+)? \| 0 % \| \(the reference\) \|", text), text
        assert re.search(rf"\| 90 \| {pol} \| .* \| 9\d % \| ", text), text
        cell = r"( [^|]+ → [^|]+; (beyond|within) the noise[^|]* \|)"
        assert re.search(rf"\| partition \(40\) \| {pol} \|{cell}{{7}}$", text, re.M), text
        # a conclusion is the numbers of results.csv: the latency's own measure, beyond the noise
        ref = [float(by[(f"{pol}/ideal", k)]["neighbour_age_s_mean"]) for k in (1, 2)]
        lat = [float(by[(f"{pol}/latency=2s", k)]["neighbour_age_s_mean"]) for k in (1, 2)]
        w = welch(lat, ref)
        want = (f"| latency (2) | {pol} | {fmt_ci(_ts(pol, 't99_s', by, 'ideal'))} (n = "
                f"{len(_ts(pol, 't99_s', by, 'ideal'))}) → ")
        assert want in text, (want, text)
        want = (f"| {fmt_ci(ref, 2)} (n = 2) → {fmt_ci(lat, 2)} (n = 2), "
                f"+{100 * (sum(lat) / sum(ref) - 1):.0f} %, p = {w.p:.2g}; beyond the noise at 2 |")
        assert w.p < 0.05 and want in text.split(f"| latency (2) | {pol} |")[1].split("\n")[0], (want, text)
        for seed in (1, 2):
            # the measured effect of each impairment shows in its own metric
            ideal = by[(f"{pol}/ideal", seed)]
            assert float(by[(f"{pol}/latency=2s", seed)]["neighbour_age_s_mean"]) >= 2.0
            assert float(ideal["neighbour_age_s_mean"]) < 0.5
            assert int(by[(f"{pol}/bandwidth=500", seed)]["messages_dropped"]) > 0 == int(ideal["messages_dropped"])
    # both policies fly from the same starts, drawn for the safe one
    starts = {json.loads((tmp_path / "runs" / r["run"] / "scenario.json").read_text())["initial"]
              .__repr__() for r in rows if r["seed"] == "1"}
    assert len(starts) == 1
    events = (tmp_path / "runs" / by[("faithful/partition=40s", 1)]["run"] / "events.jsonl").read_text()
    assert '"partitioned"' in events and '"healed"' in events
    assert re.search(r"- \*\*Separation, safe\*\*: \d+ violations over every point", text), text
    assert re.search(r"\| 40 s \| faithful \| 2/2 \| [1-9]\d* \| ", text), text  # healed and reconverged
    assert (tmp_path / "figures" / "comms.png").stat().st_size > 10_000


@pytest.mark.long
def test_the_comms_study_s_real_process_subset_flies_the_single_process_trajectories(tmp_path):
    from deploy.comms_study import comms_report

    report = comms_report(tmp_path, seeds=1, workers=2, duration_s=60.0, base=_small(500.0, 2), losses=(0.5,),
                          latencies_s=(1.0,), bandwidths_bps=(1000.0,), edges=(1.0,), partitions_s=(20.0,),
                          partition_at=10.0)
    text = report.read_text()
    assert "byte for byte, in **12/12**; the same values of every measure above in **12/12**." in text, text


def test_the_safety_report_gives_intervals_and_the_cost_of_safety_by_welch(tmp_path):
    from deploy.paper import safety_report

    report = safety_report(tmp_path, seeds=2, workers=2, distributed=False, cases=(("n2", 2, False),), n_radio=2,
                           losses=(0.0, 0.5), latencies_ms=(), duration_s=150.0, base=_small(500.0, 2))
    text = report.read_text()
    assert "Welch's t-test" in text and "95 % confidence interval" in text
    welch_cell = r"[+−]\d+\.\d s, p = [\d.e-]+: (beyond|within) the noise"
    assert _interval(rf"\| n2-safe \| 2/2 \| MEAN \| MEAN \| MEAN % \| 0 \| 0.0 \| \d+\.\d \| 0 \| "
                     rf"vs n2-faithful: {welch_cell} \|").search(text), text
    assert _interval(r"\| n2-faithful \| 2/2 \| MEAN \| MEAN \| MEAN % \|").search(text)
    assert re.search(rf"\| loss=0.5 \| 2/2 \|.*\| vs loss=0: {welch_cell} \|", text)
    assert re.search(rf"n2: [+−]\d+\.\d % \({welch_cell}\)", text)
    assert len((tmp_path / "results.csv").read_text().splitlines()) == 1 + 2 * 2 + 2 * 2


def test_a_run_that_fails_is_recorded_the_others_complete_and_a_rerun_retries_it(tmp_path):
    """One grid point's scenario file disappears after the experiment was checked: its runs
    fail at run time (in the pool's processes), the other point's runs complete."""
    from deploy.experiment import SweepFailed, raise_failures, run_experiment

    doomed = tmp_path / "doomed.toml"
    doomed.write_text(SCEN.read_text())
    e = load_experiment(exp_file(tmp_path, f"""
        seeds = 2
        scenarios = ["SCEN", "{doomed}"]
        [grid]
        duration = [8.0]
    """))
    doomed.rename(tmp_path / "moved.toml")
    out = tmp_path / "out"
    rows, lines = run_experiment(e, out, workers=2)
    bad = [r for r in rows if r["status"] == "failed"]
    assert len(rows) == 4 and [r["seed"] for r in bad] == [1, 2] and all(r["group"].startswith("doomed") for r in bad)
    for r in bad:
        run_dir = out / "runs" / r["run"]
        info = json.loads((run_dir / "failed.json").read_text())
        assert info["reason"] == r["failure"] and "doomed.toml" in info["reason"] and "\n" not in info["reason"]
        assert info["log"] == r["failure_log"] == str(run_dir / "failure.log")
        assert "Traceback" in Path(info["log"]).read_text() and r["ticks"] is None
    good = [r for r in rows if r["status"] == "ok"]
    assert sorted(r["ticks"] for r in good) == [41, 41] and all(r["failure"] == "" for r in good)
    csv_rows = (out / "results.csv").read_text().splitlines()
    assert len(csv_rows) == 5 and sum(",failed," in x for x in csv_rows) == 2
    assert any("(2 failed)" in line for line in lines)
    with pytest.raises(SweepFailed) as ei:
        raise_failures(rows)
    assert ei.value.exit_code == 1 and "2 of 4 runs failed" in str(ei.value)
    assert all(r["run"] in str(ei.value) and r["failure_log"] in str(ei.value) for r in bad)
    # the file is back: a rerun retries the failed runs only and keeps the finished ones
    kept = {r["run"]: (out / "runs" / r["run"] / "summary.json").stat().st_mtime_ns for r in good}
    (tmp_path / "moved.toml").rename(doomed)
    rows, _ = run_experiment(e, out, workers=1)
    assert [r["status"] for r in rows] == ["ok"] * 4 and sorted(r["ticks"] for r in rows) == [41] * 4
    assert {r: (out / "runs" / r / "summary.json").stat().st_mtime_ns for r in kept} == kept
    assert not any((out / "runs" / r["run"] / "failed.json").exists() for r in rows)


def test_the_cli_lists_a_failed_run_finishes_the_others_and_exits_1(tmp_path, capsys, monkeypatch):
    import deploy.experiment as ex

    p = exp_file(tmp_path, """
        seeds = 3
        scenarios = ["SCEN"]
        [grid]
        duration = [8.0]
    """)
    real = ex.run_job

    def flaky(job, root):  # an injected failure of seed 2, in this process (--workers 1)
        if job.seed == 2:
            raise RuntimeError("the disk is full\nsecond line")
        return real(job, root)

    monkeypatch.setattr(ex, "run_job", flaky)
    out = tmp_path / "out"
    assert main(["experiment", str(p), "--out", str(out), "--workers", "1"]) == 1
    cap = capsys.readouterr()
    assert cap.out.strip() == str(out / "results.csv")  # written, with every run
    assert "1 of 3 runs failed" in cap.err and "RuntimeError: the disk is full" in cap.err
    assert "second line" not in cap.err  # the reason is one line; the whole message is in the log
    assert "second line" in (out / "runs" / "paper-baseline__duration=8.0__s2__inproc" / "failure.log").read_text()
    assert str(out / "runs" / "paper-baseline__duration=8.0__s2__inproc" / "failure.log") in cap.err
    assert "Traceback (most recent call last)" not in cap.err  # the traceback is in the log, not here
    text = (out / "results.csv").read_text()
    assert text.count(",ok,") == 2 and text.count(",failed,RuntimeError: the disk is full,") == 1
    monkeypatch.setattr(ex, "run_job", real)
    assert main(["experiment", str(p), "--out", str(out), "--workers", "1"]) == 0  # retried
    assert (out / "results.csv").read_text().count(",ok,") == 3


def test_an_experiment_file_named_freely_loads(tmp_path):
    """The default name is the file's: spaces, accents and long names are directory names."""
    for stem in ("my exp", "étude", "x" * 100):
        p = tmp_path / f"{stem}.toml"
        p.write_text(f'seeds = 1\nscenarios = ["{SCEN}"]\n')
        assert load_experiment(p).name == stem


def test_two_scenario_files_of_one_name_are_refused_not_merged(tmp_path):
    """Run directories are named after the scenario file's name: two files of one name in
    different directories would be one run reported twice, so the file is refused."""
    for d in ("a", "b"):
        (tmp_path / d).mkdir()
        (tmp_path / d / "s.toml").write_text(SCEN.read_text())
    with pytest.raises(ScenarioError) as ei:
        load_experiment(exp_file(tmp_path, f"""
            seeds = 1
            scenarios = ["{tmp_path / 'a' / 's.toml'}", "{tmp_path / 'b' / 's.toml'}"]
        """))
    assert ei.value.problems[0][0] == "scenarios" and "share the run directory" in ei.value.problems[0][1]


class LateBug(Policy):
    """Flies straight, then its own bug at tick 5 (after the scenario's first-decision check)."""

    def decide(self, obs: Observation) -> Decision:
        if obs.tick >= 5:
            raise ZeroDivisionError("a bug that shows late")
        return Decision(w=0.0)


def test_a_run_that_does_not_complete_is_a_failed_run_not_a_result(tmp_path):
    """A run that did not end by its own end condition (here: a UAV lost to its policy's
    bug) is no result: its row is failed with the reason, it is left out of the means, and
    the experiment says so (exit status 1); a finished run whose files were damaged or
    edited since, or whose scenario file changed, is run again rather than read back."""
    from deploy.experiment import SweepFailed, raise_failures, run_experiment

    bad = tmp_path / "bad.toml"
    text = SCEN.read_text()
    assert 'policy = "antiflock"' in text and "count = 5" in text
    bad.write_text(text.replace('policy = "antiflock"', 'policy = "antiflock"\npolicies = { "1" = '
                                                        '"tests.test_experiment:LateBug" }'))
    good = tmp_path / "good.toml"
    good.write_text(SCEN.read_text())
    e = load_experiment(exp_file(tmp_path, f"""
        seeds = 1
        workers = 1
        scenarios = ["{good}", "{bad}"]
        [grid]
        duration = [4.0]
    """))
    out = tmp_path / "out"
    rows, lines = run_experiment(e, out, workers=1)
    by = {r["group"].split("__")[0]: r for r in rows}
    assert by["good"]["status"] == "ok" and by["bad"]["status"] == "failed", rows
    assert "not complete" in by["bad"]["failure"] and "\n" not in by["bad"]["failure"]
    assert by["bad"]["t99_s"] is None and any("(1 failed)" in line for line in lines)
    with pytest.raises(SweepFailed):
        raise_failures(rows)
    good_dir = out / "runs" / by["good"]["run"]
    for damage in ('[1]', '{"finished": true}'):  # read back, each is not a result: run again
        before = (good_dir / "metrics.csv").stat().st_mtime_ns
        (good_dir / "summary.json").write_text(damage)
        rows, _ = run_experiment(e, out, workers=1)
        assert {r["group"].split("__")[0]: r["status"] for r in rows}["good"] == "ok"
        assert (good_dir / "metrics.csv").stat().st_mtime_ns != before
    (good_dir / "metrics.csv").write_bytes((good_dir / "metrics.csv").read_bytes()[:50])
    rows, _ = run_experiment(e, out, workers=1)
    assert {r["group"].split("__")[0]: r["status"] for r in rows}["good"] == "ok"
    good.write_text(SCEN.read_text().replace("count = 5", "count = 4"))  # the scenario edited: another job
    rows, _ = run_experiment(e, out, workers=1)
    assert {r["group"].split("__")[0]: r["uavs"] for r in rows}["good"] == 4


@pytest.mark.parametrize("key, value", [("t99_s", "12.5"), ("t99_s", True), ("bytes_per_uav_s", [1]),
                                        ("uavs", {"n": 2}), ("min_separation_m", float("nan")),
                                        ("rejoin_convergence_ticks", ["x"]), ("map_recovery_ticks", 7),
                                        ("rejoin_convergence_ticks", [1, float("inf")])])
def test_a_summary_whose_measures_are_not_numbers_is_no_result(tmp_path, key, value):
    """The measures a results row and the studies read from a finished run's summary are
    numbers (or null) as the world writes them: a summary edited to hold anything else
    there is damaged, not a row of strings (or a traceback in a study's statistics)."""
    from antiflock_agents.mission import MissionSpec
    from deploy.experiment import run_result
    from sim_world.engine import InprocEngine

    run = tmp_path / "r"
    InprocEngine(MissionSpec(uavs=2, duration_s=2.0, stop_coverage=None), out=run).run()
    assert not isinstance(run_result(run), str)
    s = json.loads((run / "summary.json").read_text())
    s[key] = value
    (run / "summary.json").write_text(json.dumps(s))
    why = run_result(run)
    assert isinstance(why, str) and why.startswith(f"summary.json damaged: {key} is not"), why


def test_names_that_no_directory_can_have_are_one_line(tmp_path):
    """The experiment's name is its output directory and a run's directory is named after its
    scenario file and grid point: 100 emoji were a name of 400 bytes ('File name too long'
    as a traceback), a newline went through; a run directory name beyond 255 bytes too."""
    for name in ("\U0001f681" * 100, "a\nb", "a\\b"):
        p = exp_file(tmp_path, f'name = {json.dumps(name, ensure_ascii=False)}\nseeds = 1\nscenarios = ["SCEN"]\n')
        with pytest.raises(ScenarioError) as ei:
            load_experiment(p)
        assert ei.value.problems[0][0] == "name", ei.value.problems
    long_scen = tmp_path / ("s" * 240 + ".toml")
    long_scen.write_text(SCEN.read_text())
    with pytest.raises(ScenarioError) as ei:
        load_experiment(exp_file(tmp_path, f'seeds = 1\nscenarios = ["{long_scen}"]\n[grid]\nduration = [8.0]\n'))
    assert ei.value.problems[0][0] == "grid" and "more than a file name holds" in ei.value.problems[0][1]
