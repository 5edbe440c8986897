import json

import limb_swaps  # experiments/, on the tests' path (pyproject.toml)
import numpy as np
import pytest
import table1


def test_episodes_are_the_runs_of_swapped_frames():
    flags = np.array([1, 1, 0, np.nan, 1, 1, 1, np.nan, 1, 0, 0, 1])
    assert limb_swaps.episodes(flags) == [(0, 2), (4, 3), (8, 1), (11, 1)]
    assert limb_swaps.episodes(np.zeros(5)) == []


def test_summary_and_figure_of_a_table1_folder(tmp_path):
    """Two test subjects of one cell (by hand: legs swapped in 3 + 2 of 8 + 8 frames,
    one frame undecidable, episodes of 3 and 2 frames); the validation subject 6 is
    left out, as table1.json names subjects 1..2."""
    (tmp_path / "tracks").mkdir()
    (tmp_path / "table1.json").write_text(json.dumps({"config": {"first_subject": 1,
                                                                 "subjects": 2}}))
    legs = {1: [0, 1, 1, 1, 0, 0, 0, 0], 2: [0, 0, np.nan, 0, 0, 0, 1, 1], 6: [1] * 8}
    for s, flags in legs.items():
        swapped = np.stack([np.array(flags, float), np.zeros(8)], 1)
        for method in ("M3", "M5"):
            np.savez(tmp_path / "tracks" / f"walking-crawl-loose-c8-s{s}-{method}-0123abcd.npz",
                     rms_deg=np.arange(8.0), limbs_swapped=swapped)
    tracks = {"x": table1.saved_tracks(tmp_path)}
    got = limb_swaps.summary(tracks)["x"]
    assert list(got) == ["walking-crawl-loose-c8"]
    assert got["walking-crawl-loose-c8"]["M5"] == {
        "swapped_pct": round(100 * 5 / 15, 2), "episodes": 2, "mean_episode_frames": 2.5,
        "longest_episode_frames": 3}
    arms = limb_swaps.summary(tracks, "arms")["x"]["walking-crawl-loose-c8"]["M3"]
    assert arms["swapped_pct"] == 0.0 and arms["episodes"] == 0
    drawn = limb_swaps.figure(tracks, None, ["M3", "M5"], "legs", tmp_path / "f.png")
    assert drawn == "walking-crawl-loose-c8-s1" and (tmp_path / "f.png").stat().st_size > 0
    with pytest.raises(ValueError, match="no folder has tracks of walking-walk"):
        limb_swaps.figure(tracks, "walking-walk-loose-c8-s1", ["M3"], "legs",
                          tmp_path / "g.png")
