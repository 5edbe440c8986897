import empty_frames  # experiments/, on the tests' path (pyproject.toml)
import jax
import numpy as np
import pytest

from jaxvh import synth, tracker


def test_recovery_counts_frames_until_the_excess_stays_within_tolerance():
    unbroken = np.full(20, 2.0)
    broken = unbroken.copy()
    broken[6:] += [5.0, 0.5, 3.0, 0.2, 0.1, 0.0, 0.3, 0.9, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    (gap,) = empty_frames.recovery(unbroken, broken, [5], 1, tolerance=1.0, window=10, hold=5)
    assert gap["gap"] == 5
    assert gap["frames_to_recover"] == 4          # frames 9-13 (k = 4-8) are all within 1
    np.testing.assert_allclose(gap["excess_deg"], broken[6:16] - 2.0)
    (gap,) = empty_frames.recovery(unbroken, broken, [5], 1, tolerance=1.0, window=10, hold=1)
    assert gap["frames_to_recover"] == 2
    (gap,) = empty_frames.recovery(unbroken, broken, [5], 1, tolerance=0.05, window=10, hold=5)
    assert gap["frames_to_recover"] is None
    (gap,) = empty_frames.recovery(unbroken, broken, [4], 2, tolerance=1.0, window=3, hold=1)
    assert gap["frames_to_recover"] == 2          # a gap of frames 4-5: counted from frame 6


def test_blanked_empties_only_the_named_frames():
    seq = synth.generate("walk", "tight", 4, 4, progress=False)
    broken = empty_frames.blanked(seq, [1, 2])
    assert not broken.packed_silhouettes[[1, 2]].any()
    np.testing.assert_array_equal(broken.packed_silhouettes[[0, 3]], seq.packed_silhouettes[[0, 3]])
    assert seq.packed_silhouettes[1].any()        # the input is left as it was


def test_a_broken_track_equals_the_unbroken_one_up_to_its_gap_and_stays_finite(trained):
    _, m, _ = trained
    seq = synth.generate("walk", "loose", 8, 8, subject=2, seed=0, progress=False)
    tr = tracker.make_tracker(m, seq.rig, seq.grid, method="M5",
                              body_height=seq.subject.height, n_particles=32)
    good, bad = empty_frames.track_pair(tr, tracker.default_params(), jax.random.key(0), seq,
                                        empty_frames.blanked(seq, [4]))
    np.testing.assert_array_equal(bad["joint_angles"][:4], good["joint_angles"][:4])
    assert list(np.flatnonzero(~bad["valid"])) == [4] and good["valid"].all()
    assert np.isfinite(bad["joint_angles"]).all() and np.isfinite(bad["latent"]).all()


@pytest.mark.parametrize("argv", [["--blank", "0"], ["--blank", "299"], ["--blank", "10,11",
                                  "--gap-length", "2"], ["--hold", "40"], ["--methods", "M6"],
                                  ["--subjects", "0"], ["--tolerance", "0"], ["--clips", "dance"]])
def test_bad_arguments_are_usage_errors(argv):
    with pytest.raises(SystemExit):
        empty_frames.parse_args(argv)


def test_summary_averages_the_excess_per_window_and_leaves_windows_past_the_data_empty():
    track = {"finite": True, "lost_exactly_the_empty_frames": True, "rms_deg_unbroken": 2.0,
             "rms_deg_broken": 2.5,
             "gaps": [{"frames_to_recover": 2, "excess_deg": [3.0, 1.0, 2.0, 0.0, 1.0]},
                      {"frames_to_recover": None, "excess_deg": [6.0, 0.0, 0.0, 4.0, 2.0]}]}
    s = empty_frames.summary([track])
    assert s["excess_deg"] == {"1-3": 2.0, "4-10": 1.75, "11-30": None}
    assert (s["gaps"], s["not_recovered"], s["frames_to_recover_max"]) == (2, 1, 2)
