"""The method registry (harness.methods): the built-ins, and a method from a package that is
not this repository's, installed the way a user would (pip, its entry point), run with
`hil run --method` and judged with `hil test`."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from harness import methods
from harness.config import ConfigError, from_dict
from plants.errors import UserError

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "toy_method"
ROOT = Path(__file__).resolve().parents[2]


def test_the_built_ins_are_the_papers_methods():
    reg = methods.registry()
    assert list(reg)[:4] == ["hiloc", "ff", "fb", "rti"]
    assert [reg[n].uses_alg1 for n in ("hiloc", "ff", "fb", "rti")] == [False, True, True, True]
    assert methods.label("hiloc") == "HIL-OC" and methods.label("unknown") == "unknown"


def test_an_unknown_method_is_a_one_line_error():
    with pytest.raises(ConfigError, match=r"config method\.name: expected one of hiloc, ff, fb, rti.*'magic'"):
        from_dict({"method": {"name": "magic"}})
    with pytest.raises(UserError, match="method 'magic': expected one of"):
        methods.entry("magic")


@pytest.fixture(scope="module")
def toy_site(tmp_path_factory) -> Path:
    """The toy package installed with pip into a folder of its own (not into this venv)."""
    site = tmp_path_factory.mktemp("site")
    src = tmp_path_factory.mktemp("src") / "toy_method"
    shutil.copytree(FIXTURE, src)     # pip builds in the source folder: not in the repository
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation",
                    "--no-index", "--target", str(site), str(src)],
                   check=True, cwd=src, env={**os.environ, "PIP_NO_CACHE_DIR": "1"})
    assert (site / "toy_method" / "__init__.py").is_file()
    return site


def _hil(site: Path, *args, cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(site), str(ROOT)])}
    return subprocess.run([sys.executable, "-m", "harness.cli", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=600)


def test_a_method_from_an_installed_package_runs_and_is_judged(toy_site, tmp_path):
    cfg = tmp_path / "toy.toml"
    cfg.write_text('[task]\nT = 0.1\n[method]\nname = "toy"\noptions = {torque = 0.05, trials = 2}\n')
    r = _hil(toy_site, "run", "--config", str(cfg), "--out", str(tmp_path), "--name", "toy", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    r = _hil(toy_site, "analyze", str(tmp_path / "toy.mcap"), "--json", str(tmp_path / "toy.json"),
             cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    summary = json.loads((tmp_path / "toy.json").read_text())
    # the log says which method ran and that it decided when to stop
    assert len(summary["trials"]) == 2 and summary["stopped"] == "toy: trials done"
    assert any(e[0] == "start" and e[1].startswith("toy on virtual") for e in summary["events"])

    scen = tmp_path / "scenario.toml"
    scen.write_text('[scenario]\nname = "toy"\n[task]\nT = 0.1\n'
                    '[method]\nname = "toy"\noptions = {trials = 2}\n'
                    '[[expect]]\nkind = "completes"\ntrials = 2\n'
                    '[[expect]]\nkind = "log_readable"\n')
    r = _hil(toy_site, "test", str(scen), "--out", str(tmp_path / "tests"), cwd=tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "PASS" in r.stdout


def test_without_the_package_the_name_is_refused(tmp_path):
    r = subprocess.run([sys.executable, "-m", "harness.cli", "run", "--method", "toy"], cwd=tmp_path,
                       env={**os.environ, "PYTHONPATH": str(ROOT)}, capture_output=True, text=True)
    assert r.returncode != 0 and "Traceback" not in r.stderr
    assert "method.name: expected one of hiloc, ff, fb, rti, got 'toy'" in r.stderr


def test_algorithm1_says_how_far_it_got_and_a_budget_that_does_not_apply_is_a_warning(tmp_path, capsys,
                                                                                        monkeypatch):
    """Algorithm 1 on the model was half a minute of silence (minutes at T = 4 s): a line every
    PROGRESS_S (0 here: every iteration, so the test never waits on the clock); and --trials
    for a one-trial method was silently ignored."""
    import subprocess
    import sys
    from harness import methods
    from harness.config import Config
    monkeypatch.setattr(methods, "PROGRESS_S", 0.0)
    cfg = Config().with_overrides(task={"T": 0.05}, method={"name": "fb"})
    methods.alg1_cached(cfg, cfg.make_problem(), cfg.make_model(), tmp_path / "cache")
    lines = [x for x in capsys.readouterr().err.splitlines() if x.startswith("Algorithm 1: iteration ")]
    assert lines and lines[0].startswith("Algorithm 1: iteration 1 of at most"), lines
    r = subprocess.run([sys.executable, "-m", "harness.cli", "run", "--method", "fb", "--set", "task.T=0.05",
                        "--trials", "3", "--out", str(tmp_path)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "hil: warning: --trials 3: fb runs one trial (it does not learn between trials)" in r.stderr
    assert [e.name for e in methods.BUILTIN if e.one_trial] == ["ff", "fb", "rti"]


def test_hiloc_started_at_the_models_optimum_runs_ffs_inputs_first(tmp_path):
    """`method.start = "model"`: HIL-OC's first trial is Algorithm 1's optimum on the model,
    open loop: the same measured cost as the FF session (the same inputs on the same plant),
    and the next trial is HIL-OC's update around it."""
    from harness.config import Config
    from harness.log.analyze import open_log
    from harness.session import Session

    def costs(**method):
        cfg = Config().with_overrides(task={"T": 0.2}, method=method,
                                      output={"dir": str(tmp_path), "name": method["name"] + method.get("start", "")})
        res = Session(cfg, out=lambda *_: None).run()
        return [t["summary"]["cost"] for t in open_log(res.path).trials()]

    assert methods.needs_alg1(Config().with_overrides(method={"start": "model"}))
    assert not methods.needs_alg1(Config())
    ff = costs(name="ff")
    started = costs(name="hiloc", start="model", max_trials=2)
    zero = costs(name="hiloc", max_trials=1)
    assert len(ff) == 1 and len(started) == 2
    assert started[0] == ff[0] and started[0] != zero[0]
    with pytest.raises(ConfigError, match=r"config method\.start: expected one of zero, model"):
        from_dict({"method": {"start": "optimum"}})


def test_replanned_trial_1_is_the_learned_models_optimum_with_its_feedback(tmp_path):
    """`method.replan = 1` after `start = "model"`: trial 1 applies, at every measured state
    of the log, what the model learned from trial 0's logged data plans (box-DDP from trial
    0's controls, controller.replan) with its feedback around the model's prediction; the
    log's dx is measured against that prediction; trial 2 is HIL-OC's step again."""
    import numpy as np

    from controller.learning import ArmLearner
    from controller.replan import model_optimum
    from harness.config import Config
    from harness.log.analyze import open_log
    from harness.session import Session

    cfg = Config().with_overrides(task={"T": 0.2}, output={"dir": str(tmp_path), "name": "replan"},
                                  method={"start": "model", "replan": 1, "max_trials": 3, "stop_margin": 0.5})
    res = Session(cfg, out=lambda *_: None).run()
    trials = open_log(res.path).trials()
    assert [t["complete"] for t in trials] == [True] * 3
    problem, s = cfg.make_problem(), cfg.method
    learner = ArmLearner(problem, cfg.make_model(), prior_scale=s.learn_prior)
    learner.update(trials[0]["X"], trials[0]["U"])
    assert learner.report()["updated"]
    plan = model_optimum(problem, learner.model, trials[0]["U"], max_iter=s.replan_iter, feedback_mu=s.replan_mu)
    policy = plan.policy(problem)
    st = trials[1]["steps"]
    st = st[st["final"] == 0]
    want = np.array([policy(int(j), x) for j, x in zip(st["j"], st["x"])])
    np.testing.assert_allclose(st["u"], want, rtol=0, atol=1e-12)
    np.testing.assert_allclose(st["dx"], st["x"] - plan.X[st["j"]], rtol=0, atol=1e-12)
    assert trials[1]["summary"]["alpha"] == 0.0 and trials[2]["summary"]["alpha"] > 0
    assert trials[1]["summary"]["cost"] < trials[0]["summary"]["cost"]
