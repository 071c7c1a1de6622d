"""The composite skill score (assessment/skill.py), its leave-one-out validation
(assessment/validation.py), the labels CSV and ``lapsight reference evaluate`` (issue 15)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from lapsight.assessment.skill import (
    DESIGN,
    K_CHOICES,
    MIN_REFERENCE,
    PRIOR_SD_LOG,
    ScoreDesign,
    SkillModel,
    _auc_se,
    _gaussian_threshold,
    _learned_weights,
    _threshold_for_specificity,
    _weights,
    auc,
    candidate_keys,
    fit_skill_model,
)
from lapsight.assessment.validation import LabelledSession, leave_one_out
from lapsight.errors import FormatError
from lapsight.formats.labels import read_labels
from tests.conftest import cli

# Two metrics that separate (experts faster, and - against the old rule's assumption - with a
# LONGER left path, as on the real needle-passing trials) and three that are noise.
SEPARATING = {"left.mean_speed_mm_s": (8.0, 5.0), "left.path_length_mm": (900.0, 650.0)}
NOISE = ("right.idle_time_s", "right.movements", "bimanual.tip_distance_mean_mm")


def _sessions(n_e: int, n_n: int, seed: int = 1) -> tuple[list[dict], list[dict]]:
    rng = np.random.default_rng(seed)

    def one(expert: bool) -> dict:
        m = {k: float(v[0 if expert else 1] * math.exp(rng.normal(0, 0.06)))
             for k, v in SEPARATING.items()}  # fmt: skip
        m.update({k: float(rng.uniform(20, 60)) for k in NOISE})
        m["bimanual.task_time_s"] = float(rng.uniform(90, 110))  # the same for both classes
        return m

    return [one(True) for _ in range(n_e)], [one(False) for _ in range(n_n)]


def test_auc_is_mann_whitney_per_column():
    a = np.array([[3.0, 1.0], [4.0, 1.0]])
    b = np.array([[1.0, 1.0], [3.0, 2.0]])
    np.testing.assert_allclose(auc(a, b), [(1 + 1 + 0.5 + 1) / 4, (0.5 + 0 + 0.5 + 0) / 4])
    from scipy.stats import mannwhitneyu

    rng = np.random.default_rng(0)
    x, y = rng.normal(size=(7, 3)), rng.normal(0.5, size=(6, 3))
    u = mannwhitneyu(x, y, axis=0).statistic
    np.testing.assert_allclose(auc(x, y), u / (7 * 6))


def test_learned_model_finds_the_separating_metrics_and_their_real_direction():
    experts, novices = _sessions(8, 7)
    model = fit_skill_model(experts, novices, task="free")
    assert model.learned and not model.withheld and model.n_others == 7
    used = {m.key for m in model.metrics if m.weight > 0}
    assert used and used <= set(SEPARATING)  # K is chosen in the fold: no noise metric
    by_key = {m.key: m for m in model.metrics}
    # learned from the data: the experts' longer path counts as better here
    path = by_key["left.path_length_mm"]
    assert path.direction == +1 and path.log and path.auc is not None and path.auc > 0.9
    assert by_key["left.mean_speed_mm_s"].direction == +1
    assert math.isclose(sum(m.weight for m in model.metrics), 1.0)
    op = model.operating
    assert op is not None and op.specificity is not None and op.specificity >= 0.85
    centre = dict(experts[0])
    for m in model.metrics:  # a session at the experts' centre scores 0
        centre[m.key] = math.exp(m.centre) if m.log else m.centre
    assert model.score(centre).score == pytest.approx(0.0, abs=1e-9)
    new_e, new_n = _sessions(3, 3, seed=7)
    assert all(model.score(s).at_expert_level for s in new_e)
    assert not any(model.score(s).at_expert_level for s in new_n)
    worst = model.score(new_n[0]).to_improve(2)
    assert worst and worst[0].key in SEPARATING and worst[0].contribution < 0
    assert model.score(new_n[0]).sd > 0


def test_assumed_model_uses_the_key_metrics_and_says_specificity_is_unknown():
    experts, _ = _sessions(5, 0)
    model = fit_skill_model(experts, task="free")
    assert not model.learned
    used = [m for m in model.metrics if m.weight > 0]
    assert {m.key for m in used} == {"bimanual.task_time_s", "left.path_length_mm",
                                     "right.idle_time_s"}  # fmt: skip
    assert all(m.direction == -1 for m in used)  # all three: lower is better (reference.BETTER)
    op = model.operating
    assert op is not None and op.specificity is None and "specificity unknown" in op.how
    assert op.sensitivity is not None and op.sensitivity >= 0.8


def test_too_few_experts_withhold_the_verdict_and_no_scale_is_zero():
    experts, _ = _sessions(MIN_REFERENCE - 1, 0)
    model = fit_skill_model(experts, task="free")
    s = model.score(experts[0])
    assert s.at_expert_level is None and s.score is None
    assert "needs at least 3" in s.reason and model.withheld == s.reason
    same = [dict(experts[0]) for _ in range(4)]  # four identical experts: sd 0 without a prior
    model = fit_skill_model(same, task="free")
    scales = [m.scale for m in model.metrics]
    assert min(scales) > 0
    log_scales = [m.scale for m in model.metrics if m.log]
    assert log_scales == pytest.approx([PRIOR_SD_LOG * math.sqrt(2 / 5)] * len(log_scales))


def test_a_session_without_most_of_the_weight_is_withheld_with_the_metrics_named():
    experts, novices = _sessions(6, 6)
    model = fit_skill_model(experts, novices, task="free")
    bare = {"right.idle_time_s": 30.0}
    s = model.score(bare)
    assert s.at_expert_level is None and "lacks most" in s.reason
    assert "left.mean_speed_mm_s" in s.reason


def test_experts_and_novices_alike_withhold_the_verdict():
    experts, _ = _sessions(4, 0)
    model = fit_skill_model(experts, [dict(s) for s in experts], task="free")  # the same people
    s = model.score(experts[0])
    assert s.at_expert_level is None and "no metric separates" in s.reason


def test_threshold_for_specificity():
    e = np.array([1.0, 2.0, 3.0])
    n = np.array([-1.0, 0.0, 0.5, 2.5])
    tau = _threshold_for_specificity(e, n, 0.75)  # one of four others may pass: 2.5
    assert tau == pytest.approx((0.5 + 1.0) / 2)  # the next expert up, not the other
    assert (n < tau).mean() >= 0.75
    tau = _threshold_for_specificity(e, n, 1.0)
    assert tau == pytest.approx((2.5 + 3.0) / 2) and (n < tau).all()
    assert _threshold_for_specificity(e, n, 0.0) == pytest.approx(-2.0)  # all pass, finite


def test_candidate_keys_leave_out_book_keeping_and_repeats():
    keys = ["left.task_time_s", "bimanual.task_time_s", "left.time_detected_s",
            "bimanual.handedness_left", "bimanual.handedness_right", "bimanual.target_time_s",
            "left.sparc", "left.mean_speed_mm_s"]  # fmt: skip
    assert candidate_keys(keys, learned=True) == [
        "bimanual.task_time_s", "bimanual.handedness_left", "left.sparc", "left.mean_speed_mm_s"
    ]  # fmt: skip
    assert candidate_keys(keys, learned=False) == ["bimanual.task_time_s", "left.sparc"]


# ------------------------------------------------------------ the score's design options -----

STUDIED = [
    ScoreDesign(duration=True),
    ScoreDesign(max_corr=0.8),
    ScoreDesign(threshold="gaussian"),
    ScoreDesign(k_rule="one_se"),
    ScoreDesign(k_rule="average"),
    ScoreDesign(weighting="shrunken_t"),
    ScoreDesign(duration=True, max_corr=0.8, threshold="gaussian"),
]


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"threshold": "median"}, "ScoreDesign.threshold"),
        ({"k_rule": "best"}, "ScoreDesign.k_rule"),
        ({"weighting": "t"}, "ScoreDesign.weighting"),
        ({"max_corr": 0.0}, "ScoreDesign.max_corr"),
        ({"max_corr": 1.5}, "ScoreDesign.max_corr"),
    ],
)
def test_score_design_says_what_is_wrong(kwargs, message):
    with pytest.raises(ValueError, match=message):
        ScoreDesign(**kwargs)


def _timed_sessions(n_e: int, n_n: int, seed: int = 4) -> tuple[list[dict], list[dict]]:
    """Sessions whose left path length is a rate times the task time (9 mm/s for experts, 6 for
    novices) and whose task times spread 50-200 s in both classes: the path separates only once
    the duration is partialled out."""
    rng = np.random.default_rng(seed)

    def one(expert: bool) -> dict:
        T = float(rng.uniform(50, 200))
        return {
            "bimanual.task_time_s": T,
            "left.path_length_mm": (9.0 if expert else 6.0) * T,
            "right.idle_time_s": float(rng.uniform(20, 60)),
            "right.sparc": float(rng.uniform(-6, -4)),
        }

    return [one(True) for _ in range(n_e)], [one(False) for _ in range(n_n)]


def test_duration_adjustment_removes_a_pure_duration_effect():
    experts, novices = _timed_sessions(7, 7)
    plain = fit_skill_model(experts, novices, task="free")
    model = fit_skill_model(experts, novices, task="free", design=ScoreDesign(duration=True))
    by_key = {m.key: m for m in model.metrics}
    path = by_key["left.path_length_mm"]
    # log path = log rate + 1·log T within each class: Eq. D's pooled within-class slope is 1
    assert path.duration_slope == pytest.approx(1.0, abs=1e-9)
    assert path.auc == pytest.approx(1.0)  # the adjusted path separates perfectly ...
    plain_path = next(m for m in plain.metrics if m.key == "left.path_length_mm")
    assert plain_path.auc is not None and plain_path.auc < 1.0  # ... the raw one does not
    assert by_key["right.sparc"].duration_slope == 0.0  # not a whole-trial total
    assert by_key["bimanual.task_time_s"].duration_slope == 0.0
    assert model.duration_centre == pytest.approx(
        np.median([math.log(e["bimanual.task_time_s"]) for e in experts])
    )
    # A session twice as long with twice the path has the same adjusted path feature
    s1 = {**experts[0]}
    s2 = {**s1, "bimanual.task_time_s": 2 * s1["bimanual.task_time_s"],
          "left.path_length_mm": 2 * s1["left.path_length_mm"]}  # fmt: skip
    z1 = {c.key: c.z for c in model.score(s1).contributions}
    z2 = {c.key: c.z for c in model.score(s2).contributions}
    assert path.weight > 0 and z1["left.path_length_mm"] is not None
    assert z2["left.path_length_mm"] == pytest.approx(z1["left.path_length_mm"], abs=1e-9)
    f = np.array(model.expert_features)[:, [m.key for m in model.metrics].index(path.key)]
    np.testing.assert_allclose(f, math.log(9.0) + model.duration_centre, atol=1e-9)
    # The adjustment needs labelled sessions of both classes: an assumed model has none
    assumed = fit_skill_model(experts, task="free", design=ScoreDesign(duration=True))
    assert all(m.duration_slope == 0.0 for m in assumed.metrics)


def test_a_redundant_metric_is_passed_over():
    a = np.array([0.9, 0.88, 0.8, 0.5])
    corr = np.eye(4)
    corr[0, 1] = corr[1, 0] = 0.95
    d, w = _learned_weights(a, 2)
    np.testing.assert_allclose(w, [0.5, 0.5, 0.0, 0.0])
    d, w = _learned_weights(a, 2, corr, 0.8)
    np.testing.assert_allclose(w, [0.5, 0.0, 0.5, 0.0])  # the 0.95-correlated twin skipped
    np.testing.assert_array_equal(d, [1, 1, 1, 1])
    d, w = _learned_weights(a, 3, corr, 0.8)  # no fourth: an AUC of 0.5 separates nothing
    np.testing.assert_allclose(w, [0.5, 0.0, 0.5, 0.0])


def test_averaged_weights_fall_with_rank_and_sum_to_one():
    from lapsight.assessment.skill import _Fit

    J = 10
    a = np.linspace(0.95, 0.55, J)  # already in rank order
    fit = _Fit(np.zeros(J), np.ones(J), a, np.zeros(J), 0.0, np.eye(J), np.zeros(J))
    d, w = _weights(fit, 0, ScoreDesign(k_rule="average"))
    expected = [sum(1 / k for k in K_CHOICES if k >= r) / len(K_CHOICES) for r in range(1, J + 1)]
    np.testing.assert_allclose(w, expected)  # Eq. K
    np.testing.assert_array_equal(d, np.ones(J))  # every AUC above 0.5: higher is better
    assert w.sum() == pytest.approx(1.0) and w[-1] == 0.0 and (np.diff(w) <= 0).all()


def test_shrunken_t_weights_soft_threshold_at_the_next_metric():
    from lapsight.assessment.skill import _Fit

    t = np.array([4.0, -3.0, 1.0, 0.5])
    fit = _Fit(np.zeros(4), np.ones(4), np.full(4, 0.5), np.zeros(4), 0.0, np.eye(4), t)
    d, w = _weights(fit, 2, ScoreDesign(weighting="shrunken_t"))
    # Eq. W: Δ = |t| of the third = 1; w ∝ (3, 2, 0, 0)
    np.testing.assert_allclose(w, [0.6, 0.4, 0.0, 0.0])
    np.testing.assert_array_equal(d, [1, -1, 1, 1])


def test_gaussian_threshold_and_the_auc_standard_error():
    others = np.array([0.0, 1.0, 2.0, 3.0])  # mean 1.5, sd 1.29099 (n - 1)
    assert _gaussian_threshold(others, 0.85) == pytest.approx(1.5 + 1.0364334 * 1.2909944, 1e-6)
    assert _gaussian_threshold(others, 0.5) == pytest.approx(1.5)
    assert math.isfinite(_gaussian_threshold(others, 1.0))  # capped, finite for JSON
    # Hanley & McNeil 1982, A = 0.8 with 10 of each: Q1 = 2/3, Q2 = 0.71111, SE² = 1.04 / 100
    assert _auc_se(0.8, 10, 10) == pytest.approx(math.sqrt(0.0104), abs=1e-9)
    assert _auc_se(1.0, 5, 5) == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("design", STUDIED, ids=repr)
def test_every_design_learns_nothing_from_the_held_out_session(design):
    experts, novices = _timed_sessions(6, 6)
    sessions = _labelled(experts, novices)
    ev = leave_one_out(sessions, "free", design=design)
    assert ev.design == design and ev.to_json()["design"]["k_rule"] == design.k_rule
    changed = [dict(s.metrics) for s in sessions]
    changed[0] = {k: v * (3 if k == "bimanual.task_time_s" else 50)
                  for k, v in changed[0].items()}  # fmt: skip
    sessions2 = [LabelledSession(s.name, s.skill, s.rating, m, {}, {})
                 for s, m in zip(sessions, changed, strict=True)]  # fmt: skip
    ev2 = leave_one_out(sessions2, "free", design=design)
    r1, r2 = ev.folds[0].result, ev2.folds[0].result
    assert r2.threshold == r1.threshold and r2.operating == r1.operating
    assert [(c.key, c.weight) for c in r2.contributions] == [
        (c.key, c.weight) for c in r1.contributions
    ]
    assert ev2.folds[1].result.threshold != ev.folds[1].result.threshold  # it trains the others


@pytest.mark.parametrize("design", [DESIGN, *STUDIED], ids=repr)
def test_a_reference_of_two_experts_withholds_the_verdict_with_the_reason(design):
    experts, novices = _timed_sessions(2, 5)
    model = fit_skill_model(experts, novices, task="free", design=design)
    s = model.score(experts[0])
    assert s.at_expert_level is None and s.score is None
    assert s.reason == (
        "the reference has 2 expert sessions; the verdict needs at least 3: record more expert "
        "sessions of this task"
    )


def test_a_model_with_duration_slopes_round_trips_and_old_models_still_load():
    experts, novices = _timed_sessions(7, 7)
    model = fit_skill_model(experts, novices, task="free", design=ScoreDesign(duration=True))
    back = SkillModel.from_dict(json.loads(json.dumps(model.to_dict())))
    assert back == model
    assert back.score(novices[0]).score == pytest.approx(model.score(novices[0]).score)
    assert "duration_centre" in model.to_dict()
    plain = fit_skill_model(experts, novices, task="free")
    old = plain.to_dict()  # no metric adjusted: stored as before the duration keys existed
    assert "duration_centre" not in old and all("duration_slope" not in m for m in old["metrics"])
    assert SkillModel.from_dict(old) == plain


def _labelled(experts, novices, inter=()):
    out = []
    for skill, group in (("expert", experts), ("novice", novices), ("intermediate", inter)):
        for i, m in enumerate(group):
            rating = 10.0 + 10 * (skill == "expert") + 5 * (skill == "intermediate") + i * 0.1
            out.append(LabelledSession(f"{skill}{i}", skill, rating, m, {}, {}))
    return out


def test_leave_one_out_never_learns_from_the_held_out_session():
    experts, novices = _sessions(6, 6)
    inter, _ = _sessions(2, 0, seed=3)
    sessions = _labelled(experts, novices, inter)
    ev = leave_one_out(sessions, "free")
    assert ev.n == {"expert": 6, "intermediate": 2, "novice": 6}
    assert ev.intermediates()[1] == 2  # scored, reported apart, never trained on
    assert ev.auc is not None and ev.auc >= 0.95
    assert ev.rates.balanced_accuracy is not None and ev.rates.balanced_accuracy >= 0.9
    assert ev.spearman_rho is not None and ev.spearman_rho > 0.5
    assert len(ev.failing()) <= 1
    # Make the first expert absurd: its own fold's threshold and weights do not move.
    changed = [dict(s.metrics) for s in sessions]
    changed[0] = {k: v * 50 for k, v in changed[0].items()}
    sessions2 = [LabelledSession(s.name, s.skill, s.rating, m, {}, {})
                 for s, m in zip(sessions, changed, strict=True)]  # fmt: skip
    ev2 = leave_one_out(sessions2, "free")
    assert ev2.folds[0].result.threshold == ev.folds[0].result.threshold
    assert [c.weight for c in ev2.folds[0].result.contributions] == [
        c.weight for c in ev.folds[0].result.contributions
    ]
    assert ev2.folds[1].result.threshold != ev.folds[1].result.threshold  # it trains the others
    js = ev.to_json()
    for key in ("auc", "balanced_accuracy", "sensitivity", "specificity", "spearman_rho", "n"):
        assert key in js
    json.dumps(js)


def test_labels_file_errors_name_the_line(tmp_path):
    f = tmp_path / "labels.csv"
    f.write_text("trajectory,skill,score\na.csv,expert,20\nsub/b.csv,Novice,\n")
    rows = read_labels(f)
    assert [r.skill for r in rows] == ["expert", "novice"]
    assert rows[0].path == tmp_path / "a.csv" and rows[1].score is None and rows[1].line == 3
    for text, message in (
        ("trajectory,level\na.csv,expert\n", "lacks skill"),
        ("trajectory,skill\na.csv,master\n", ":2: skill must be one of expert"),
        ("trajectory,skill,score\na.csv,expert,high\n", ":2: score must be a number"),
        ("trajectory,skill\na.csv,expert\na.csv,novice\n", ":3: a.csv is labelled twice"),
        ("trajectory,skill\n", "no labelled sessions"),
    ):
        f.write_text(text)
        with pytest.raises(FormatError, match=message):
            read_labels(f)


def _trajectory(path, speed: float, seconds: float = 20.0, fps: float = 30.0, seed: int = 0):
    """Both tips moving to and fro at ``speed`` mm/s (a smooth path with a little tremor)."""
    rng = np.random.default_rng(seed)
    t = np.arange(0, seconds, 1 / fps)
    lines = ["frame,time_s,instrument,status,x_mm,y_mm,z_mm,u_px,v_px"]
    for i, ti in enumerate(t):
        for k, name in enumerate(("left", "right")):
            phase = speed / 40.0 * ti + k
            x, y = 40 * math.sin(phase), 20 * math.cos(1.3 * phase)
            z = 5 * math.sin(0.7 * phase) + rng.normal(0, 0.05)
            lines.append(f"{i},{ti:.4f},{name},detected,{x - 60 * (k == 0):.3f},{y:.3f},{z:.3f},"
                         "nan,nan")  # fmt: skip
    path.write_text("\n".join(lines) + "\n")


def test_reference_evaluate_cli_on_labelled_trajectories(tmp_path, capsys):
    (tmp_path / "t").mkdir()
    labels = ["trajectory,skill,score"]
    for i in range(4):
        _trajectory(tmp_path / "t" / f"e{i}.csv", speed=30 + 2 * i, seed=i)
        labels.append(f"t/e{i}.csv,expert,{20 + i}")
        _trajectory(tmp_path / "t" / f"n{i}.csv", speed=12 + 2 * i, seed=10 + i)
        labels.append(f"t/n{i}.csv,novice,{10 + i}")
    labels.append("t/missing.csv,novice,9")
    (tmp_path / "labels.csv").write_text("\n".join(labels) + "\n")
    out = tmp_path / "loo.json"
    code = cli("reference", "evaluate", "--task", "needle-passing",
               "--labels", tmp_path / "labels.csv", "--json", out)  # fmt: skip
    printed = capsys.readouterr()
    assert code == 1  # one session could not be read: said, and the others' figures kept
    assert "missing.csv" in printed.err and "1 of the labelled sessions" in printed.err
    data = json.loads(out.read_text())
    assert data["n"] == {"expert": 4, "intermediate": 0, "novice": 4}
    assert data["auc"] == pytest.approx(1.0)
    assert data["balanced_accuracy"] >= 0.75
    assert len(data["folds"]) == 8 and data["old_rule"]["sensitivity"] is not None
    assert "leave-one-out over 4 experts, 4 novices" in printed.out
    assert "old rule" in printed.out and "e0" in printed.out
    assert data["design"] == {"duration": False, "max_corr": None, "threshold": "empirical",
                              "k_rule": "inner", "weighting": "uniform"}  # fmt: skip
    assert "score design" not in printed.out  # the default is not announced as a study
    code = cli("reference", "evaluate", "--task", "needle-passing", "--labels",
               tmp_path / "labels.csv", "--json", out, "--duration-adjust", "--max-corr", "0.8",
               "--threshold-rule", "gaussian")  # fmt: skip
    printed = capsys.readouterr()
    data = json.loads(out.read_text())
    assert data["design"]["duration"] is True and data["design"]["max_corr"] == 0.8
    assert data["design"]["threshold"] == "gaussian"
    assert "score design (a study, not the default)" in printed.out


# ------------------------------------------------------------ other trackers' kinematics -----


def test_read_foreign_long_and_wide_files(tmp_path):
    from lapsight.formats.imports import ImportSpec, read_foreign

    long = tmp_path / "em.csv"
    long.write_text("t;tool;X;Y;Z\n0.0;a;0.010;0.020;0.030\n0.1;a;0.011;0.020;nan\n0.0;b;0;0;0\n")
    spec = ImportSpec.parse("time=t,instrument=tool,x=X,y=Y,z=Z", units="m")
    tr = read_foreign(long, spec)
    assert list(tr.instrument) == ["a", "a", "b"] and list(tr.frame) == [0, 1, 0]
    np.testing.assert_allclose(tr.xyz_mm[0], [10.0, 20.0, 30.0])
    assert list(tr.status) == ["detected", "lost", "detected"]
    wide = tmp_path / "robot.txt"
    wide.write_text("1 2 3 4 5 6\n1.5 2 3 4 5 6.5\n")
    spec = ImportSpec.parse("left.x=#1,left.y=#2,left.z=#3,right.x=#4,right.y=#5,right.z=#6",
                            units="cm", rate_hz=10)  # fmt: skip
    tr = read_foreign(wide, spec)
    np.testing.assert_allclose(tr.time_s, [0, 0, 0.1, 0.1])
    assert list(tr.instrument) == ["left", "right", "left", "right"]
    np.testing.assert_allclose(tr.xyz_mm[3], [40.0, 50.0, 65.0])
    with pytest.raises(FormatError, match="no column 'W'; the header has t, tool, X, Y, Z"):
        read_foreign(long, ImportSpec.parse("time=t,x=X,y=Y,z=W"))
    with pytest.raises(FormatError, match="positions count from #1"):
        read_foreign(wide, ImportSpec.parse("x=#0,y=#1,z=#2", rate_hz=30))
    with pytest.raises(FormatError, match="no header, so name its columns by position"):
        read_foreign(wide, ImportSpec.parse("x=a,y=b,z=c", rate_hz=30))
    for text, rate, message in (
        ("x=a,y=b", 30.0, "no z"),
        ("x=a,y=b,z=c", None, "--rate"),
        ("x=a,y=b,z=c,left.x=d,left.y=e,left.z=f", 30.0, "not both"),
        ("speed=a", 30.0, "ROLE=COLUMN"),
    ):
        with pytest.raises(ValueError, match=message):
            ImportSpec.parse(text, rate_hz=rate)


def _wide_session(path, metres: bool, speed: float = 30.0, seconds: float = 20.0, seed=0):
    """A robot-log-like file: both tools in one row, no header, 30 Hz."""
    rng = np.random.default_rng(seed)
    k = 0.001 if metres else 1.0
    rows = []
    for ti in np.arange(0, seconds, 1 / 30):
        p = speed / 40.0 * ti
        left = (40 * math.sin(p) - 60, 20 * math.cos(1.3 * p), 5 * math.sin(0.7 * p))
        right = (40 * math.sin(p + 1), 20 * math.cos(1.3 * p + 1), rng.normal(0, 0.05))
        rows.append(" ".join(f"{v * k:.7f}" for v in (*left, *right)))
    path.write_text("\n".join(rows) + "\n")


WIDE = "left.x=#1,left.y=#2,left.z=#3,right.x=#4,right.y=#5,right.z=#6"


def test_assess_reads_other_trackers_and_doubts_implausible_units(tmp_path, capsys):
    f = tmp_path / "robot.txt"
    _wide_session(f, metres=True)
    db = tmp_path / "db.sqlite"
    args = ["assess", f, "--columns", WIDE, "--rate", "30", "--no-save", "--db", db,
            "--json", tmp_path / "m.json"]  # fmt: skip
    assert cli(*args) == 0
    err = capsys.readouterr().err
    assert "too little for hands" in err and "--units m" in err  # metres read as mm
    assert cli(*args, "--units", "m") == 0
    assert "too little for hands" not in capsys.readouterr().err
    data = json.loads((tmp_path / "m.json").read_text())
    path = data["metrics"]["instruments"]["left"]["path_length_mm"]
    assert 300 < path < 1000  # 20 s at about 30 mm/s, in millimetres now
    assert "left.region_share" in data["metrics"]["missing"]  # needs a rig: said, not guessed
    assert cli("assess", f, "--units", "m", "--no-save", "--db", db) == 2
    assert "give --columns too" in capsys.readouterr().err


def test_reference_build_from_a_folder_and_from_labels_then_assess_and_history(tmp_path, capsys):
    experts = tmp_path / "experts"
    experts.mkdir()
    for i in range(4):
        _wide_session(experts / f"e{i}.txt", metres=False, speed=30 + 2 * i, seed=i)
    db = tmp_path / "db.sqlite"
    imp = ("--columns", WIDE, "--rate", "30")
    assert cli("reference", "build", "--task", "knot-tying", "--from", experts, *imp,
               "--db", db) == 0  # fmt: skip
    out = capsys.readouterr().out
    assert "reference from 4 expert sessions" in out and "directions assumed" in out
    slow = tmp_path / "slow.txt"
    _wide_session(slow, metres=False, speed=10, seed=9)
    # Three sessions of a slow trainee (the same file: --again stores it each time), never at
    # expert level.
    for k in range(3):
        out_files = ("--out", tmp_path / f"r{k}.html", "--json", tmp_path / "a.json")
        assert cli("assess", slow, "--task", "knot-tying", "--trainee", "Tom", *imp,
                   "--db", db, *out_files, "--again") == 0  # fmt: skip
    out = capsys.readouterr().out
    assert "not at expert level: skill score" in out and "what to improve first" in out
    skill = json.loads((tmp_path / "a.json").read_text())["skill_score"]
    assert skill["at_expert_level"] is False and skill["score"] < skill["threshold"]
    assert "sensitivity of 90%" in skill["operating_point"]["how"]
    assert cli("history", "--trainee", "Tom", "--db", db) == 0
    out = capsys.readouterr().out
    assert out.count("below") == 3 and "not yet proficient: 0 of 2" in out

    labels = ["trajectory,skill"] + [f"experts/e{i}.txt,expert" for i in range(4)]
    for i in range(3):
        _wide_session(tmp_path / f"n{i}.txt", metres=False, speed=12 + i, seed=20 + i)
        labels.append(f"n{i}.txt,novice")
    (tmp_path / "labels.csv").write_text("\n".join(labels) + "\n")
    assert cli("reference", "build", "--task", "knot-tying", "--labels", tmp_path / "labels.csv",
               *imp, "--db", db) == 0  # fmt: skip
    out = capsys.readouterr().out
    assert "3 labelled non-expert sessions (directions and weights learned" in out
    assert cli("reference", "build", "--task", "knot-tying", "--from", experts,
               "--labels", tmp_path / "labels.csv", "--db", db) == 2  # fmt: skip


SHARED_TRIALS = Path(__file__).resolve().parents[2] / "shared" / "data" / "jigsaws-needle-passing"


@pytest.mark.skipif(not (SHARED_TRIALS / "labels.csv").exists(), reason="no shared JIGSAWS trials")
def test_the_documented_needle_passing_figures_hold():
    """docs/metrics.md's leave-one-out table, from the shared real trials (not shipped)."""
    from lapsight.assessment.validation import labelled_sessions

    sessions, skipped = labelled_sessions(SHARED_TRIALS / "labels.csv", "needle-passing")
    assert skipped == [] and len(sessions) == 20
    ev = leave_one_out(sessions, "needle-passing")
    assert ev.n == {"expert": 8, "intermediate": 5, "novice": 7}
    assert ev.auc == pytest.approx(0.786, abs=0.001)
    assert ev.rates.sensitivity == pytest.approx(5 / 8) and ev.rates.specificity == pytest.approx(
        6 / 7
    )
    assert ev.old_rates.sensitivity == pytest.approx(1 / 8)
    assert ev.old_rates.specificity == pytest.approx(5 / 7)
    assert ev.spearman_rho == pytest.approx(0.327, abs=0.001)
    assert ev.intermediates() == (5, 5)
    for m in ev.metrics:  # physically sane: SPARC negative, paths in millimetres
        if m.key.endswith(".sparc"):
            assert all(s.metrics[m.key] < 0 for s in sessions)
    paths = [s.metrics[f"{h}.path_length_mm"] for s in sessions for h in ("left", "right")]
    assert min(paths) > 300 and max(paths) < 1500


# docs/metrics.md's design log: (design, AUC, sensitivity, specificity, rho) leave-one-out
DESIGN_LOG = [
    (ScoreDesign(duration=True), 0.643, 4 / 8, 4 / 7, 0.447),
    (ScoreDesign(max_corr=0.8), 0.679, 4 / 8, 5 / 7, 0.491),
    (ScoreDesign(threshold="gaussian"), 0.786, 6 / 8, 5 / 7, 0.327),
    (ScoreDesign(duration=True, max_corr=0.8), 0.661, 5 / 8, 5 / 7, 0.479),
    (ScoreDesign(duration=True, threshold="gaussian"), 0.643, 3 / 8, 4 / 7, 0.447),
    (ScoreDesign(max_corr=0.8, threshold="gaussian"), 0.679, 4 / 8, 5 / 7, 0.491),
    (ScoreDesign(duration=True, max_corr=0.8, threshold="gaussian"), 0.661, 5 / 8, 4 / 7, 0.479),
    (ScoreDesign(k_rule="one_se"), 0.661, 3 / 8, 5 / 7, 0.483),
    (ScoreDesign(k_rule="average"), 0.714, 1 / 8, 6 / 7, 0.359),
    (ScoreDesign(k_rule="average", threshold="gaussian"), 0.714, 3 / 8, 5 / 7, 0.359),
    (ScoreDesign(weighting="shrunken_t"), 0.750, 2 / 8, 5 / 7, 0.493),
    (ScoreDesign(weighting="shrunken_t", threshold="gaussian"), 0.750, 4 / 8, 5 / 7, 0.493),
]


@pytest.mark.skipif(not (SHARED_TRIALS / "labels.csv").exists(), reason="no shared JIGSAWS trials")
def test_the_documented_design_log_holds():
    """docs/metrics.md's table of the designs tried, from the shared real trials."""
    from lapsight.assessment.validation import labelled_sessions

    sessions, _ = labelled_sessions(SHARED_TRIALS / "labels.csv", "needle-passing")
    for design, a, sens, spec, rho in DESIGN_LOG:
        ev = leave_one_out(sessions, "needle-passing", design=design)
        got = (ev.auc, ev.rates.sensitivity, ev.rates.specificity, ev.spearman_rho)
        assert got == pytest.approx((a, sens, spec, rho), abs=0.001), design
        assert ev.intermediates() == (5, 5), design
