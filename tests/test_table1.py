from types import SimpleNamespace

import numpy as np
import pytest
import table1  # experiments/, on the tests' path (pyproject.toml)


class _Rendered(Exception):
    """Raised by the stand-in renderer to stop a run at its first rendering."""


def test_the_training_and_filter_seeds_follow_seed_unless_set():
    a = table1.parse_args(["--seed", "3"])
    assert (a.seed, a.train_seed, a.filter_seed) == (3, 3, 3)
    a = table1.parse_args(["--seed", "3", "--train-seed", "5", "--filter-seed", "7"])
    assert (a.seed, a.train_seed, a.filter_seed) == (3, 5, 7)
    assert a.dynamics_order == "auto"
    assert table1.parse_args(["--dynamics-order", "2"]).dynamics_order == 2


def test_the_training_subject_takes_the_named_fields_from_other_seeds(tmp_path, monkeypatch):
    """--train-subject-from height=0,skirt=1: the training sequence's subject is subject 0
    of --train-seed with height and skirt those of subject 0 of seeds 0 and 1; its model
    is cached apart from the unaltered subject's."""
    a = table1.parse_args(["--train-seed", "5", "--train-subject-from", "skirt=1,height=0"])
    assert a.train_subject_from == {"height": 0, "skirt": 1}
    calls = []

    def render(clip, clothing, n_cameras, frames, subject, seed, **kw):
        calls.append((subject, seed))
        raise _Rendered

    monkeypatch.setattr(table1.synth, "generate", render)
    with pytest.raises(_Rendered):
        table1.run(table1.parse_args(["--clips", "walking=walk", "--train-seed", "5",
                                      "--train-subject-from", "skirt=1,height=0",
                                      "--out", str(tmp_path)]))
    (subject, seed), = calls
    own, seed0, seed1 = (table1.synth.make_subject(0, s) for s in (5, 0, 1))
    assert seed == 5 and subject.height == seed0.height and subject.skirt == seed1.skirt
    assert subject._replace(height=own.height, skirt=own.skirt) == own
    stems = {table1.model_stem(tmp_path, "walking", "walk", "loose", 300, 5, "auto", f)
             for f in ({}, None, {"height": 0}, {"height": 1}, {"girth": 0})}
    assert len(stems) == 4


@pytest.mark.parametrize("fields", ["waist=0", "height", "height=x"])
def test_a_bad_training_subject_field_is_a_usage_error(capsys, fields):
    with pytest.raises(SystemExit) as exit_:
        table1.parse_args(["--train-subject-from", fields])
    assert exit_.value.code == 2
    assert "--train-subject-from must be FIELD=SEED pairs" in capsys.readouterr().err


@pytest.mark.parametrize("clips, message", [("dance=moonwalk", "unknown motion 'moonwalk'"),
                                            ("dance_a", "motion=clip pairs")])
def test_a_bad_clip_is_a_usage_error(capsys, clips, message):
    with pytest.raises(SystemExit) as exit_:
        table1.parse_args(["--clips", clips])
    assert exit_.value.code == 2
    assert message in capsys.readouterr().err


def test_the_training_seed_draws_the_training_subject(tmp_path, monkeypatch):
    """The first sequence a run renders is the training subject 0 of --train-seed; the
    test subjects, rendered after the model and the plans, keep --seed."""
    calls = []

    def render(clip, clothing, n_cameras, frames, subject, seed, **kw):
        calls.append((clip, subject, seed, frames))
        raise _Rendered

    monkeypatch.setattr(table1.synth, "generate", render)
    args = table1.parse_args(["--clips", "walking=walk", "--seed", "3", "--train-seed", "5",
                              "--train-frames", "40", "--out", str(tmp_path)])
    with pytest.raises(_Rendered):
        table1.run(args)
    assert calls == [("walk", 0, 5, 40)]

    # With the model given, the training subject of --train-seed is rendered next (its
    # hulls size the carving plans and make the orientation templates); after it,
    # validation subject 6 of --seed (M5's w_input is chosen on it), or test subject 1
    # without M5.
    _given_model_and_plans(monkeypatch)
    monkeypatch.setattr(table1.tracker, "with_hull_templates", lambda tr, seq: tr)

    def views(clip, clothing, frames, subject, seed, cameras):
        calls.append((clip, subject, seed, frames))
        if subject != 0:
            raise _Rendered
        return {c: None for c in cameras}

    monkeypatch.setattr(table1, "studio_views", views)
    for extra, train_seed, subject, frames in (
            (["--train-seed", "5"], 5, 6, args.frames),
            (["--orientation-templates", "training"], 3, 6, args.frames),
            (["--orientation-templates", "training", "--methods", "M1,M4"], 3, 1, args.frames)):
        calls.clear()
        with pytest.raises(_Rendered):
            table1.run(table1.parse_args(["--clips", "walking=walk", "--seed", "3",
                                          "--methods", "M1,M5", "--out", str(tmp_path),
                                          *extra]))
        assert calls == [("walk", 0, train_seed, 300), ("walk", subject, 3, frames)]


def _given_model_and_plans(monkeypatch):
    plan = SimpleNamespace(**{k: 1 for k in table1.carve.LIST_FIELDS})
    monkeypatch.setattr(table1, "trained_model",
                        lambda *a: (SimpleNamespace(body_height=1.7), {}, "digest"))
    monkeypatch.setattr(table1, "sized_plans", lambda views: {8: plan, 4: plan})
    # The stand-in model has no training poses to pair with their mirror images.
    monkeypatch.setattr(table1.tracker, "with_mirror_mode", lambda tr: tr)


def test_m5s_w_input_the_start_and_the_direct_mode_are_the_triple_of_lowest_validation_error(
        tmp_path, monkeypatch):
    """Stand-in tracks err by a set amount per (cameras, subject, w_input, start, direct
    mode). With the direct mode on, the means over validation subjects 6 and 7 are, with
    8 cameras, 2.0 / 1.75 (w_input 0.1 / 1e6, start rvm) and 2.5 / 2.0 (start direct),
    and with 4 cameras 1.5 / 2.5 and 1.0 / 2.0. With it off they are 2.5 / 1.5 / 3.0 /
    3.0 and 3.0 / 3.0 / 3.0 / 3.0. So 8 cameras choose (1e6, rvm, off) and 4 cameras
    (0.1, direct, on). The test subjects' M5 tracks then run with the triple, and M4's
    with the default w_input and the chosen start and direct mode."""
    R, D = "rvm", "direct"
    on = {
        (8, 6): {(0.1, R): 1.0, (1e6, R): 2.5, (0.1, D): 3.0, (1e6, D): 2.0},
        (8, 7): {(0.1, R): 3.0, (1e6, R): 1.0, (0.1, D): 2.0, (1e6, D): 2.0},
        (4, 6): {(0.1, R): 1.0, (1e6, R): 2.0, (0.1, D): 0.5, (1e6, D): 3.0},
        (4, 7): {(0.1, R): 2.0, (1e6, R): 3.0, (0.1, D): 1.5, (1e6, D): 1.0}}
    off = {
        (8, 6): {(0.1, R): 2.0, (1e6, R): 2.0, (0.1, D): 3.0, (1e6, D): 3.0},
        (8, 7): {(0.1, R): 3.0, (1e6, R): 1.0, (0.1, D): 3.0, (1e6, D): 3.0},
        (4, 6): {(0.1, R): 3.0, (1e6, R): 3.0, (0.1, D): 3.0, (1e6, D): 3.0},
        (4, 7): {(0.1, R): 3.0, (1e6, R): 3.0, (0.1, D): 3.0, (1e6, D): 3.0}}
    used = []

    def track(out, tag, tr, params, key, seq):
        w = round(float(params.w_input), 6)
        s = int(tag.split("-s")[1].split("-")[0])
        c = int(tag.split("-c")[1].split("-")[0])
        if s >= 6:
            err = (on if tr.direct_mode else off)[c, s][w, tr.start]
        else:
            used.append((c, tr.method, w, tr.start, tr.direct_mode))
            err = 1.0
        frames = np.full(4, err)
        return {"rms_deg": frames, "geodesic_deg": frames, "heading_error_deg": frames,
                "valid": np.ones(4), "overflow": np.zeros(4), "ess": frames,
                "step_s": np.full(4, 0.01),
                "limbs_swapped": np.array([[1, 0], [0, 0], [np.nan, 0], [0, np.nan]])}

    _given_model_and_plans(monkeypatch)
    monkeypatch.setattr(table1, "studio_views",
                        lambda *a: {c: SimpleNamespace(subject=SimpleNamespace(height=1.7))
                                    for c in (8, 4)})
    monkeypatch.setattr(table1, "track_cached", track)
    monkeypatch.setattr(table1, "figure6", lambda *a: None)
    monkeypatch.setattr(table1, "figure7", lambda *a: None)
    result = table1.run(table1.parse_args(
        ["--clips", "walking=walk", "--methods", "M3,M4,M5", "--subjects", "2", "--frames", "4",
         "--diagnose-every", "0", "--orientation-templates", "training",
         "--direct-mode-choices", "on,off", "--out", str(tmp_path)]))
    assert (result["config"]["orientation_templates"], result["config"]["mirror_mode"],
            result["config"]["direct_mode_choices"]) == ("training", "on", ["on", "off"])
    chosen = result["w_input"]["walking"]
    assert (chosen["8"]["chosen"], chosen["8"]["start"], chosen["8"]["direct_mode"]) == (
        1e6, R, "off")
    assert (chosen["4"]["chosen"], chosen["4"]["start"], chosen["4"]["direct_mode"]) == (
        pytest.approx(0.1), D, "on")
    assert chosen["8"]["validation_rms_deg"] == pytest.approx(
        {"0.1/rvm/direct on": 2.0, "1e+06/rvm/direct on": 1.75, "0.1/direct/direct on": 2.5,
         "1e+06/direct/direct on": 2.0, "0.1/rvm/direct off": 2.5,
         "1e+06/rvm/direct off": 1.5, "0.1/direct/direct off": 3.0,
         "1e+06/direct/direct off": 3.0})
    assert chosen["4"]["validation_rms_deg"]["0.1/direct/direct on"] == pytest.approx(1.0)
    # M3 reads neither the start nor the direct mode: its tracks run with the defaults.
    assert sorted(set(used)) == [(4, "M3", 0.1, R, False), (4, "M4", 0.1, D, True),
                                 (4, "M5", 0.1, D, True), (8, "M3", 0.1, R, False),
                                 (8, "M4", 0.1, R, False), (8, "M5", 1e6, R, False)]
    assert "| walking/8 | 1e+06 / rvm / direct off | 0.1/rvm/direct on: 2.00, " in (
        table1.markdown(result))
    assert "direct mode chosen per cell" in table1.markdown(result)
    # Of the decidable frames, one in three with the legs swapped, none with the arms.
    assert result["legs_swapped_pct"]["walking"]["4"]["M5"] == pytest.approx(100 / 3)
    assert result["arms_swapped_pct"]["walking"]["8"]["M4"] == 0.0


def test_source_digest_follows_the_sources(tmp_path):
    (tmp_path / "sub").mkdir()
    (tmp_path / "a.py").write_text("x = 1\n")
    (tmp_path / "sub" / "b.py").write_text("y = 2\n")
    (tmp_path / "notes.txt").write_text("not source")
    first = table1.source_digest.__wrapped__(tmp_path)
    (tmp_path / "notes.txt").write_text("changed, still not source")
    assert table1.source_digest.__wrapped__(tmp_path) == first
    (tmp_path / "sub" / "b.py").write_text("y = 3\n")
    assert table1.source_digest.__wrapped__(tmp_path) != first


def test_unswapped_rms_leaves_out_the_frames_with_limbs_swapped():
    track = {"rms_deg": np.array([30.0, 3.0, 40.0, 4.0]),
             "limbs_swapped": np.array([[1, 0], [0, np.nan], [np.nan, 1], [0, 0]])}
    assert table1.unswapped_rms(track) == pytest.approx(np.sqrt((9 + 16) / 2))
    track["limbs_swapped"][:] = 1
    assert np.isnan(table1.unswapped_rms(track))


def test_validation_subjects_may_not_be_test_subjects(capsys):
    with pytest.raises(SystemExit):
        table1.parse_args(["--subjects", "6"])
    assert "overlap the test subjects 1..6" in capsys.readouterr().err
    # One w_input, given or set in --params, one start and one direct mode (the default
    # "on") need no validation subjects.
    one = ["--subjects", "6", "--start-choices", "direct"]
    assert table1.parse_args([*one, "--w-input-choices", "0.1"]).w_input_choices == [0.1]
    assert table1.parse_args([*one, "--w-input-choices", "0.1"]).direct_mode_choices == ["on"]
    assert table1.parse_args([*one, "--params", "w_input=2"]).start_choices == ["direct"]
    with pytest.raises(SystemExit):
        table1.parse_args(["--subjects", "6", "--w-input-choices", "0.1"])
    assert "one value each of --w-input-choices" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        table1.parse_args(["--subjects", "6", "--w-input-choices", "0.1", "--start-choices",
                           "rvm", "--direct-mode-choices", "on,off"])
    assert "one value each of --w-input-choices" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        table1.parse_args(["--start-choices", "rvm,inverse"])
    assert "--start-choices must be some of rvm,direct" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        table1.parse_args(["--direct-mode-choices", "on,maybe"])
    assert "--direct-mode-choices must be some of on,off" in capsys.readouterr().err


def test_the_margin_pairs_m5_with_the_runner_up_subject_by_subject():
    rows = lambda *errs: [{"rms_deg": e} for e in errs]
    per_subject = {"dance": {"8": {"M3": rows(5.0, 5.0, 5.0), "M4": rows(2.0, 3.0, 4.0),
                                   "M5": rows(1.5, 3.2, 3.0)},
                             "4": {"M4": rows(2.0, 3.0, 4.0)}}}
    margin = table1.margins(per_subject)
    # M4 (mean 3.0) is the runner-up; the differences 0.5, -0.2, 1.0 have mean 0.4333
    # and sample standard deviation sqrt(0.72667 / 2) = 0.60277, s.e. 0.60277 / sqrt(3).
    assert set(margin) == {"dance/8"}
    m = margin["dance/8"]
    assert (m["runner_up"], m["m5_lower_subjects"], m["subjects"]) == ("M4", 2, 3)
    assert m["mean_deg"] == pytest.approx(0.43333, abs=1e-4)
    assert m["se_deg"] == pytest.approx(0.34801, abs=1e-4)
