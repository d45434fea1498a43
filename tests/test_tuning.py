"""Tuning N and τ: reproducible, resumable, shared between processes, robust to failed trials."""

import math
import subprocess
import sys
import textwrap
from pathlib import Path

import optuna
import postgres
import pytest
import torch
from torch import nn

import laplace_toolkit as lt
from laplace_toolkit.tuning import ValidationEvaluator

ROOT = Path(__file__).resolve().parents[1]


def problem(seed=0):
    torch.manual_seed(seed)
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(160, 1, generator=g) * 6
    y = torch.sin(x) + 0.1 * torch.randn(160, 1, generator=g)
    model = nn.Sequential(nn.Linear(1, 16), nn.Tanh(), nn.Linear(16, 1))
    opt = torch.optim.Adam(model.parameters(), lr=0.02)
    for _ in range(300):
        opt.zero_grad()
        ((model(x[:120]) - y[:120]) ** 2).mean().backward()
        opt.step()
    train = [(x[i:i + 40], y[i:i + 40]) for i in range(0, 120, 40)]
    val = [(x[120:140], y[120:140]), (x[140:], y[140:])]
    return lt.fit_laplace(model, train, progress=False), val


def test_tuning_is_reproducible_and_sets_the_posterior():
    post, val = problem()
    a = lt.tune(post, val, n_trials=12, objective="nll", progress=False)
    assert (post.scale, post.prior_precision) == (a.scale, a.prior_precision)
    post2, val2 = problem()
    b = lt.tune(post2, val2, n_trials=12, objective="nll", progress=False)
    assert (a.scale, a.prior_precision, a.value) == (b.scale, b.prior_precision, b.value)
    # the reported value is the objective recomputed at the chosen point
    ev = ValidationEvaluator(post, val, 30, 0)
    assert math.isclose(ev.evaluate(a.scale, a.prior_precision), a.value, rel_tol=1e-6)
    # and it is the best of the trials the study ran (not merely its starting point)
    assert a.value == min(t.value for t in a.study.trials if t.value is not None)


def test_common_random_numbers_make_the_objective_deterministic():
    """One evaluator re-scales the same draws whatever the global RNG does between trials; a second one with
    the same seed draws the same; another seed draws differently."""
    post, val = problem()
    ev = ValidationEvaluator(post, val, 30, 0, method="mc")
    first = ev.evaluate(50.0, 2.0)
    torch.manual_seed(12345)
    torch.randn(1000)  # disturb the global generator
    assert ev.evaluate(50.0, 2.0) == first
    assert ValidationEvaluator(post, val, 30, 0, method="mc").evaluate(50.0, 2.0) == first
    assert ValidationEvaluator(post, val, 30, 1, method="mc").evaluate(50.0, 2.0) != first


def test_sqlite_study_resumes(tmp_path):
    url = f"sqlite:///{tmp_path / 'tune.db'}"
    post, val = problem()
    lt.tune(post, val, n_trials=4, objective="nll", storage=url, study_name="s", progress=False)
    r = lt.tune(post, val, n_trials=3, objective="nll", storage=url, study_name="s", progress=False)
    nums = [t.number for t in r.study.trials]
    assert nums == list(range(7))


def test_a_stored_study_of_another_problem_is_refused_and_one_of_the_same_problem_joined(tmp_path):
    """A study's trials are scored on its own data: reusing its name for other validation data, another model or
    another objective would mix their values into this tuning's best (the default name is shared by every
    tuning of one storage). Refused, naming what differs, the posterior and the study unchanged; the same problem
    joins it, from another start and with other MC draws."""
    url = f"sqlite:///{tmp_path / 'tune.db'}"
    post, val = problem()
    lt.tune(post, val, n_trials=3, objective="nll", storage=url, progress=False)  # the default study name
    other_val = [(x + 0.5, y) for x, y in val]
    cases = [(problem()[0], other_val, "nll", r"reference point .* was -?[\d.]+ there and is -?[\d.]+ here"),
             (problem()[0], val, "crps", "objective 'nll' there, 'crps' here"),
             (lt.fit_laplace(nn.Sequential(nn.Linear(1, 5), nn.Tanh(), nn.Linear(5, 1)), val, progress=False), val,
              "nll", "parameters 49 there, 16 here")]
    for post_b, data, objective, reason in cases:
        before = post_b.hyperparameters
        with pytest.raises(ValueError, match="the study 'laplace_toolkit' in this storage holds the trials of "
                                             "another tuning problem .*" + reason):
            lt.tune(post_b, data, n_trials=2, objective=objective, storage=url, progress=False)
        assert post_b.hyperparameters == before
    assert len(optuna.load_study(study_name="laplace_toolkit", storage=url).trials) == 3
    lt.tune(problem()[0], val, n_trials=2, objective="nll", storage=url, progress=False)  # the same problem
    lt.tune(post, val, n_trials=2, objective="nll", storage=url, progress=False)  # from the tuned start
    mc = f"sqlite:///{tmp_path / 'mc.db'}"
    for seed in (1, 2):  # workers drawing differently score one problem: both join
        lt.tune(problem()[0], val, n_trials=2, objective="nll", method="mc", n_samples=5, seed=seed, storage=mc,
                progress=False)
    assert len(optuna.load_study(study_name="laplace_toolkit", storage=url).trials) == 7
    assert len(optuna.load_study(study_name="laplace_toolkit", storage=mc).trials) == 4


WORKER = textwrap.dedent("""
    import sys
    sys.path.insert(0, {tests!r})
    from test_tuning import problem
    import laplace_toolkit as lt
    post, val = problem()
    lt.tune(post, val, n_trials=4, objective="nll", storage=sys.argv[1], study_name="shared", progress=False,
            seed=int(sys.argv[2]))
""")


def _two_workers(tmp_path, url):
    script = tmp_path / "worker.py"
    script.write_text(WORKER.format(tests=str(ROOT / "tests")))
    procs = [subprocess.Popen([sys.executable, str(script), url, str(s)]) for s in (1, 2)]
    assert [p.wait(timeout=240) for p in procs] == [0, 0]
    study = optuna.load_study(study_name="shared", storage=url)
    assert len(study.trials) == 8
    assert len({t.number for t in study.trials}) == 8
    assert len({t.user_attrs["worker"] for t in study.trials if "worker" in t.user_attrs}) == 2


def test_two_processes_share_one_sqlite_study(tmp_path):
    _two_workers(tmp_path, f"sqlite:///{tmp_path / 'shared.db'}")


@pytest.mark.skipif(postgres.unavailable_reason() is not None, reason=str(postgres.unavailable_reason()))
def test_two_processes_share_one_postgresql_study(tmp_path):
    with postgres.postgres_server() as url:
        _two_workers(tmp_path, url)


def test_nan_and_inf_trials_get_the_worst_finite_value_and_stop_at_the_first_bad_batch():
    post, val = problem()
    calls = {"n": 0}

    def fragile(pred, y):
        calls["n"] += 1
        v = float(((pred.mean - y) ** 2 / pred.total_variance).mean())
        return float("nan") if calls["n"] % 3 == 0 else v

    def inf_sometimes(pred, y):
        calls["n"] += 1
        return math.inf if calls["n"] % 4 == 0 else float(pred.total_variance.mean())

    for obj in (fragile, inf_sometimes):
        r = lt.tune(post, val, n_trials=9, objective=obj, progress=False)
        trials = r.study.trials
        assert len(trials) == 9 and trials[0].user_attrs.get("start")
        assert all(t.state == optuna.trial.TrialState.COMPLETE for t in trials)
        bad = [t for t in trials if t.user_attrs.get("non_finite")]
        good = [t for t in trials if not t.user_attrs.get("non_finite")]
        assert bad and good
        for t in bad:  # the worst finite value recorded before it (the start's included)
            before = [u.value for u in good if u.number < t.number]
            assert t.value == pytest.approx(max(before), rel=1e-12)
        best = min(good, key=lambda t: t.value)
        assert r.value == pytest.approx(best.value, rel=1e-12)
        assert math.log10(post.scale) == pytest.approx(best.params["log10_scale"], abs=1e-12)


def test_a_non_finite_batch_stops_the_trial_there():
    post, val = problem()
    x, y = torch.cat([b[0] for b in val]), torch.cat([b[1] for b in val])
    val = [(x[i:i + 10], y[i:i + 10]) for i in range(0, len(x), 10)]  # 4 batches
    seen: list[int] = []

    def nan_from_the_first_batch(pred, y):  # called on the running prefix after each batch, then on the whole
        seen.append(len(y))
        return float("nan") if len(seen) > 1 else 1.0  # the start's evaluation (one call) is finite

    r = lt.tune(post, val, n_trials=3, objective=nan_from_the_first_batch, progress=False)
    # the start: one call; each of the 2 further trials stops after its first batch's report
    assert len(seen) == 1 + 2
    assert all(t.user_attrs.get("non_finite") for t in r.study.trials[1:])
    assert r.value == 1.0


def test_bad_ranges_and_objectives():
    post, val = problem()
    with pytest.raises(ValueError, match="low < high"):
        lt.tune(post, val, scale_range=(10.0, 1.0))
    with pytest.raises(ValueError, match="positive"):
        lt.tune(post, val, prior_range=(0.0, 1.0))
    with pytest.raises(ValueError, match="positive"):
        lt.tune(post, val, scale_range=(-1.0, 1.0))
    with pytest.raises(ValueError, match="objective='mse'"):
        lt.tune(post, val, objective="mse")
    with pytest.raises(ValueError, match="no batch"):
        lt.tune(post, [])
    # [B] targets for a [B, 1] output would broadcast to [B, B] in the validation likelihood
    flat = [(x, y[:, 0]) for x, y in val]
    for objective in ("auto", "predictive", "evidence+nll", "nll"):
        with pytest.raises(ValueError, match=r"validation targets of batch 0 have shape \(20,\).*\(20, 1\)"):
            lt.tune(post, flat, objective=objective, n_trials=2, progress=False)


@pytest.mark.parametrize("objective", ["crps", "calibration"])
def test_other_objectives_improve_on_the_start(objective):
    post, val = problem()
    r = lt.tune(post, val, n_trials=10, objective=objective, progress=False)
    assert r.value <= r.initial_value


def test_pruner_prunes_over_validation_batches():
    post, val = problem()
    r = lt.tune(post, val, n_trials=12, objective="nll", method="mc", progress=False,
                pruner=optuna.pruners.MedianPruner(n_startup_trials=2, n_warmup_steps=0))
    states = {t.state for t in r.study.trials}
    assert optuna.trial.TrialState.PRUNED in states


@pytest.mark.slow
def test_quickstart_band_grows_away_from_the_data_and_matches_a_grid(tmp_path):
    """The defaults + tune(post, val) on the quickstart: std in the gap ≥ 2× and outside ≥ 4× the std on the
    data, in-range test NLL within 0.05 of the best point of a 15×15 (N, τ) grid of the same predictive."""
    sys.path.insert(0, str(ROOT / "examples"))
    import quickstart as q

    r = q.main(["--out", str(tmp_path / "q.png"), "--landscape", str(tmp_path / "l.png"), "--trials", "10"])
    assert r["std_gap_tuned"] >= 2 * r["std_data_tuned"]
    assert r["std_outside_tuned"] >= 4 * r["std_data_tuned"]
    assert r["nll_test"] <= r["nll_grid_best"] + 0.05
    assert (tmp_path / "q.png").stat().st_size > 0 and (tmp_path / "l.png").stat().st_size > 0


def test_sequence_batches_of_different_lengths():
    """Validation windows of varying length T (outputs [B, T, D]) are pooled element by element."""
    torch.manual_seed(0)
    model = nn.Sequential(nn.Linear(3, 8), nn.Tanh(), nn.Linear(8, 2))
    g = torch.Generator().manual_seed(1)
    batches = [(torch.randn(4, t, 3, generator=g), torch.randn(4, t, 2, generator=g)) for t in (3, 5, 3)]
    post = lt.fit_laplace(model, batches, progress=False)
    ev = ValidationEvaluator(post, batches, n_samples=6, seed=0)
    value = ev.evaluate(2.0, 3.0, "nll")
    total, count = 0.0, 0
    for pred, (_, y) in zip(ev.predictions(2.0, 3.0), batches):
        total += float(lt.metrics.gaussian_nll(pred.mean, pred.total_variance, y)) * y.numel()
        count += y.numel()
    assert value == pytest.approx(total / count, rel=1e-6)
    result = lt.tune(post, batches, n_trials=3, progress=False)
    assert math.isfinite(result.value)


def test_optuna_arguments_with_an_evidence_objective_fail_clearly(tmp_path):
    post, val = problem()
    with pytest.raises(ValueError, match=r"storage, study_name apply to an Optuna study"):
        lt.tune(post, val, storage=f"sqlite:///{tmp_path / 't.db'}", study_name="s")
    with pytest.raises(ValueError, match="needs a val_loader"):
        lt.tune(post, objective="evidence+nll")


SLOW_WORKER = textwrap.dedent("""
    import sys, time
    sys.path.insert(0, {tests!r})
    from test_tuning import problem
    import laplace_toolkit as lt

    def slow_nll(pred, y):
        time.sleep(float(sys.argv[3]))
        return float(lt.metrics.gaussian_nll(pred.mean, pred.total_variance, y))

    post, val = problem()
    lt.tune(post, val, n_trials=int(sys.argv[2]), objective=slow_nll, method="mc", storage=sys.argv[1],
            study_name="mortal", progress=False, heartbeat_interval=1, grace_period=2)
""")


@pytest.mark.slow
def test_a_killed_worker_s_trial_is_failed_and_retried_by_the_next(tmp_path):
    import signal
    import time

    url = f"sqlite:///{tmp_path / 'mortal.db'}"
    script = tmp_path / "worker.py"
    script.write_text(SLOW_WORKER.format(tests=str(ROOT / "tests")))
    victim = subprocess.Popen([sys.executable, str(script), url, "5", "8"])
    deadline = time.time() + 120
    running = []
    while time.time() < deadline and not running:
        time.sleep(0.5)
        try:
            study = optuna.load_study(study_name="mortal", storage=url)
        except Exception:  # the study does not exist yet
            continue
        # running, and past its suggestions (a trial is RUNNING before it has drawn its parameters)
        running = [t for t in study.trials if t.state == optuna.trial.TrialState.RUNNING and len(t.params) == 2]
    assert running, "the first worker never started a trial"
    victim.send_signal(signal.SIGKILL)
    victim.wait(timeout=30)
    time.sleep(3)  # longer than the grace period: the dead worker's heartbeat is stale
    rescuer = subprocess.Popen([sys.executable, str(script), url, "2", "0"])
    assert rescuer.wait(timeout=240) == 0
    trials = optuna.load_study(study_name="mortal", storage=url).trials
    states = [t.state for t in trials]
    assert optuna.trial.TrialState.RUNNING not in states
    failed = [t for t in trials if t.state == optuna.trial.TrialState.FAIL]
    assert [t.number for t in failed] == [running[0].number]
    retried = [t for t in trials if t.system_attrs.get("failed_trial") == running[0].number]
    assert len(retried) == 1 and retried[0].state == optuna.trial.TrialState.COMPLETE
    assert retried[0].params == running[0].params
    # the start (recorded by the first worker when it made the study), the retried trial and one new one
    assert sum(s == optuna.trial.TrialState.COMPLETE for s in states) == 3


def test_default_sampler_follows_the_cost_of_an_evaluation(monkeypatch):
    """GP from GP_MIN_EVALUATION_SECONDS up, TPE below; ``tune`` times the start's evaluation and reports which."""
    from laplace_toolkit import tuning

    assert isinstance(tuning.default_sampler(0, tuning.GP_MIN_EVALUATION_SECONDS), optuna.samplers.GPSampler)
    assert isinstance(tuning.default_sampler(0, 0.01), optuna.samplers.TPESampler)
    post, val = problem()
    fast = lt.tune(post, val, n_trials=3, objective="nll", progress=False)
    assert fast.sampler == "TPESampler"  # this problem's evaluation takes milliseconds
    monkeypatch.setattr(tuning, "GP_MIN_EVALUATION_SECONDS", 0.0)
    post, val = problem()
    assert lt.tune(post, val, n_trials=3, objective="nll", progress=False).sampler == "GPSampler"
    post, val = problem()
    given = lt.tune(post, val, n_trials=3, objective="nll", progress=False,
                    sampler=optuna.samplers.RandomSampler(seed=0))
    assert given.sampler == "RandomSampler"


@pytest.mark.parametrize("objective", ["loo", "cluster_loo", "evidence", "evidence+nll", "nll"])
def test_the_result_holds_plain_floats_equal_to_the_posterior_s(objective):
    """Whatever optimiser set them (SciPy's, Optuna's, a closed form), the result's numbers are Python floats
    and the posterior's hyperparameters."""
    post, val = problem()
    r = lt.tune(post, None if objective in ("loo", "cluster_loo", "evidence") else val, objective=objective,
                n_trials=4, progress=False)
    numbers = (r.scale, r.prior_precision, r.noise_scale, r.value, r.initial_value)
    assert [type(v) for v in numbers] == [float] * 5, [type(v) for v in numbers]
    assert (r.scale, r.prior_precision, r.noise_scale) == (post.scale, post.prior_precision, post.noise_scale)
    assert repr(r).count("np.") == 0


@pytest.mark.parametrize("kwargs", [{}, {"noise": "output"}, {"prior": "layer"}])
def test_the_evidence_refuses_a_validation_loader_it_would_not_read(kwargs):
    """The evidence scores the training data only: given validation data it refuses, the posterior unchanged."""
    post, val = problem()
    before = post.hyperparameters
    with pytest.raises(ValueError, match="objective='evidence' .* takes no val_loader"):
        lt.tune(post, val, objective="evidence", progress=False, **kwargs)
    assert post.hyperparameters == before
