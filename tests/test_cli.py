import pytest
from typer.testing import CliRunner

from jaxvh import model, synth
from jaxvh.cli import app


@pytest.mark.parametrize("option, value, message", [("--cameras", "3", "must divide 8"),
                                                    ("--inverse", "lookup",
                                                     "inverse must be one of"),
                                                    ("--likelihood", "wide",
                                                     "likelihood must be one of")])
def test_track_refuses_a_bad_option(tmp_path, trained, option, value, message):
    model.save(trained[1], tmp_path / "m.npz")
    path = tmp_path / "seq.npz"
    synth.save(synth.generate("walk", "tight", 8, 1, progress=False), path)
    result = CliRunner().invoke(app, ["track", str(path), "--model", str(tmp_path / "m.npz"),
                                      option, value])
    assert result.exit_code != 0
    assert message in result.output
