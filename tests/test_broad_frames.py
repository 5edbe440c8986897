import broad_frames  # experiments/, on the tests' path (pyproject.toml)
import numpy as np
import pytest


def _save(folder, name, **arrays):
    (folder / "tracks").mkdir(parents=True, exist_ok=True)
    np.savez(folder / "tracks" / name, **arrays)


def test_broad_frames_splits_every_folder_on_the_first_folders_m5_width(tmp_path):
    """Frames 2 and 5 of six have a width over 4x the median (0.05): every method of
    every folder is averaged on those two and on the other four, by hand below."""
    nu = np.array([0.05, 0.05, 0.5, 0.04, 0.06, 0.3])
    seq = "dance-dance_a-loose-c4-s6"
    a, b = tmp_path / "a", tmp_path / "b"
    _save(a, f"{seq}-M5-0123abcd.npz", likelihood_width=nu,
          rms_deg=np.array([1.0, 2.0, 10.0, 3.0, 4.0, 20.0]))
    _save(a, f"{seq}-diag-150-0123abcd.npz", rms_deg=np.zeros(6))   # not a method's track
    _save(b, f"{seq}-M3-89abcdef.npz", rms_deg=np.array([5.0, 5.0, 1.0, 7.0, 7.0, 3.0]))
    _save(b, f"{seq}-M5-89abcdef.npz", likelihood_width=np.full(6, 0.05), rms_deg=np.ones(6))
    got = broad_frames.broad_frames({"landed": a, "variant": b})
    assert got == {seq: {"frames": 2, "landed M5": [15.0, 2.5], "variant M3": [2.0, 6.0],
                         "variant M5": [1.0, 1.0]}}


def test_broad_frames_reports_no_broad_frames_as_none(tmp_path):
    _save(tmp_path, "walking-walk-loose-c8-s7-M5-0123abcd.npz",
          likelihood_width=np.full(4, 0.05), rms_deg=np.array([1.0, 2.0, 3.0, 4.0]))
    row = broad_frames.broad_frames({"x": tmp_path})["walking-walk-loose-c8-s7"]
    assert row == {"frames": 0, "x M5": [None, 2.5]}


def test_broad_frames_refuses_two_tracks_of_one_sequence_and_method(tmp_path):
    for tag in ("0123abcd", "89abcdef"):
        _save(tmp_path, f"walking-walk-loose-c8-s7-M5-{tag}.npz",
              likelihood_width=np.full(4, 0.05), rms_deg=np.ones(4))
    with pytest.raises(ValueError, match="two M5 tracks of walking-walk-loose-c8-s7"):
        broad_frames.broad_frames({"x": tmp_path})


def test_broad_frames_reads_the_test_subjects_a_table1_json_names(tmp_path):
    """A table1 folder's validation subject 6 has one M5 track per w_input: with the
    folder's table1.json naming subjects 1..2 they are left out, not an error."""
    (tmp_path / "tracks").mkdir()
    (tmp_path / "table1.json").write_text('{"config": {"first_subject": 1, "subjects": 2}}')
    for name in ("walking-walk-loose-c8-s6-M5-0123abcd", "walking-walk-loose-c8-s6-M5-89abcdef",
                 "walking-walk-loose-c8-s2-M5-0123abcd"):
        _save(tmp_path, f"{name}.npz", likelihood_width=np.full(4, 0.05), rms_deg=np.ones(4))
    assert list(broad_frames.broad_frames({"x": tmp_path})) == ["walking-walk-loose-c8-s2"]
