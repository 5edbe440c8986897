import pytest
from typer.testing import CliRunner

from jaxvh import model, synth
from jaxvh.cli import app


@pytest.mark.parametrize("option, value, message", [("--cameras", "3", "must divide 8"),
                                                    ("--inverse", "lookup",
                                                     "inverse must be one of"),
                                                    ("--likelihood", "wide",
                                                     "likelihood must be one of"),
                                                    ("--start", "inverse",
                                                     "start must be one of")])
def test_track_refuses_a_bad_option(tmp_path, trained, option, value, message):
    model.save(trained[1], tmp_path / "m.npz")
    path = tmp_path / "seq.npz"
    synth.save(synth.generate("walk", "tight", 8, 1, progress=False), path)
    result = CliRunner().invoke(app, ["track", str(path), "--model", str(tmp_path / "m.npz"),
                                      option, value])
    assert result.exit_code != 0
    assert message in result.output


def test_a_missing_input_file_is_refused_in_one_line_before_anything_loads(tmp_path):
    missing = tmp_path / "nosuch.npz"
    for args in (["train", str(missing)], ["track", str(missing), "--model", str(missing)]):
        result = CliRunner().invoke(app, args)
        assert result.exit_code == 2                   # click's usage error, no traceback
        assert "does not exist" in result.output
        assert isinstance(result.exception, SystemExit)   # not the loader's FileNotFoundError


@pytest.mark.parametrize("args, message", [
    (["demo", "--motion", "moonwalk"], "unknown motion 'moonwalk'"),
    (["synth", "--motion", "moonwalk"], "available clips"),
    (["synth", "--frames", "0"], "'--frames': Input should be greater than or equal to 1"),
    (["demo", "--cameras", "0"], "'--cameras': Input should be greater than or equal to 1"),
    (["track", "{empty}", "--model", "{empty}", "--particles", "0"],
     "'--particles': Input should be greater than or equal to 1"),
    (["track", "{empty}", "--model", "{empty}", "--body-height", "-1.7"],
     "'--body-height': Input should be greater than or equal"),
    (["track", "{empty}", "--model", "{empty}", "--max-gap", "-1"],
     "'--max-gap': Input should be greater than or equal to 0"),
    (["train", "{empty}", "--dynamics-order", "3"], "must be 1, 2 or auto")])
def test_bad_options_are_usage_errors_before_any_work(tmp_path, args, message):
    empty = tmp_path / "empty.npz"           # exists: only the option is wrong
    empty.touch()
    result = CliRunner().invoke(app, [a.format(empty=empty) for a in args])
    assert result.exit_code == 2                       # click's usage error, no traceback
    assert isinstance(result.exception, SystemExit)
    assert message in " ".join(result.output.split())  # rich wraps the box's lines


def test_synth_reports_the_camera_count_in_words(tmp_path):
    for n, words in ((1, "1 frame x 1 camera of walk"), (2, "1 frame x 2 cameras of walk")):
        result = CliRunner().invoke(app, ["synth", "--motion", "walk", "--cameras", str(n),
                                          "--frames", "1", "--out", str(tmp_path / f"{n}.npz")])
        assert result.exit_code == 0, result.output
        assert words in result.output


@pytest.mark.slow
def test_track_matches_the_orientation_to_a_training_sequence_seen_by_the_same_rig(
        tmp_path, trained):
    model.save(trained[1], tmp_path / "m.npz")
    paths = {}
    for name, cams, subject in (("test", 8, 1), ("train", 8, 0), ("train4", 4, 0)):
        paths[name] = tmp_path / f"{name}.npz"
        synth.save(synth.generate("walk", "loose", cams, 4, subject, progress=False),
                   paths[name])
    run = lambda *extra: CliRunner().invoke(app, [
        "track", str(paths["test"]), "--model", str(tmp_path / "m.npz"), "--method", "M1",
        "--out", str(tmp_path / "track.npz"), *extra])
    other_rig = run("--templates-from", str(paths["train4"]))
    assert other_rig.exit_code == 2
    assert "rig is not the tracker's" in " ".join(other_rig.output.split())
    ok = run("--templates-from", str(paths["train"]), "--cameras", "4")
    assert ok.exit_code == 0, ok.output
    assert "RMS joint-angle error" in ok.output
