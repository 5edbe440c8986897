from typer.testing import CliRunner

from jaxvh import synth
from jaxvh.cli import app


def test_track_refuses_a_camera_count_that_is_no_even_subset(tmp_path):
    path = tmp_path / "seq.npz"
    synth.save(synth.generate("walk", "tight", 8, 1, progress=False), path)
    result = CliRunner().invoke(app, ["track", str(path), "--model", str(tmp_path / "m.npz"),
                                      "--cameras", "3"])
    assert result.exit_code != 0
    assert "must divide 8" in result.output


def test_track_refuses_an_unknown_inverse(tmp_path, trained):
    from jaxvh import model
    _, m, _ = trained
    model.save(m, tmp_path / "m.npz")
    path = tmp_path / "seq.npz"
    synth.save(synth.generate("walk", "tight", 8, 1, progress=False), path)
    result = CliRunner().invoke(app, ["track", str(path), "--model", str(tmp_path / "m.npz"),
                                      "--inverse", "lookup"])
    assert result.exit_code != 0
    assert "inverse must be one of" in result.output
