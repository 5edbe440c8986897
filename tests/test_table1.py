import importlib.util
from pathlib import Path
from types import SimpleNamespace

import pytest

spec = importlib.util.spec_from_file_location(
    "table1", Path(__file__).resolve().parent.parent / "experiments" / "table1.py")
table1 = importlib.util.module_from_spec(spec)
spec.loader.exec_module(table1)


class _Rendered(Exception):
    """Raised by the stand-in renderer to stop a run at its first rendering."""


def test_the_training_and_filter_seeds_follow_seed_unless_set():
    a = table1.parse_args(["--seed", "3"])
    assert (a.seed, a.train_seed, a.filter_seed) == (3, 3, 3)
    a = table1.parse_args(["--seed", "3", "--train-seed", "5", "--filter-seed", "7"])
    assert (a.seed, a.train_seed, a.filter_seed) == (3, 5, 7)
    assert a.dynamics_order == "auto"
    assert table1.parse_args(["--dynamics-order", "2"]).dynamics_order == 2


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

    # With the model and the plans given, the first rendering is test subject 1 of --seed.
    calls.clear()
    plan = SimpleNamespace(**{k: 1 for k in table1.carve.LIST_FIELDS})
    monkeypatch.setattr(table1, "trained_model",
                        lambda *a: (SimpleNamespace(body_height=1.7), {}, "digest"))
    monkeypatch.setattr(table1, "sized_plans", lambda *a: {8: plan, 4: plan})
    with pytest.raises(_Rendered):
        table1.run(args)
    assert calls == [("walk", 1, 3, args.frames)]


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
