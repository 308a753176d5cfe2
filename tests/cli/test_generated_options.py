"""The shape-space subcommands' options come from the settings dataclasses that the panel
uses too (one home for their defaults and ranges), and a bad value is refused by its option's
name before any work."""

import argparse

import pytest

from blender_sdf_recon import cli
from blender_sdf_recon.core import SDFReconError, spec
from blender_sdf_recon.core.spaces import GenerationSettings, InterpolationSettings


def parse(*argv):
    return cli.build_parser().parse_args([str(a) for a in argv])


def test_every_field_is_an_option_and_the_defaults_are_the_dataclass_s():
    ns = parse("space", "interpolate", "S", "--from", "a", "--to", "b", "--out", "o")
    assert spec.from_arguments(InterpolationSettings, ns, "interp.") == InterpolationSettings()
    ns = parse("space", "interpolate", "S", "--from", "a", "--to", "b", "--out", "o",
               "--steps", 3, "--resolution", 64, "--min-piece", 0, "--frame", "space",
               "--iterations", 10, "--device", "auto")
    assert spec.from_arguments(InterpolationSettings, ns, "interp.") == InterpolationSettings(
        steps=3, resolution=64, min_piece=0.0, frame="space", iterations=10, device="auto")
    ns = parse("space", "generate", "S", "--out", "o", "--count", 2, "--seed", 9)
    assert spec.from_arguments(GenerationSettings, ns, "gen.") == GenerationSettings(count=2,
                                                                                   seed=9)


@pytest.mark.parametrize(("argv", "message"), [
    (["space", "interpolate", "S", "--from", "a", "--to", "b", "--out", "o", "--steps", "1"],
     "--steps is 1; it must be at least 2."),
    (["space", "interpolate", "S", "--from", "a", "--to", "b", "--out", "o", "--resolution",
      "4096"], "--resolution is 4096; it must be at most 2048."),
    (["space", "interpolate", "S", "--from", "a", "--to", "b", "--out", "o", "--min-piece",
      "nan"], "--min-piece is nan; it must be a finite number."),
    (["space", "generate", "S", "--out", "o", "--count", "0"], "--count is 0; it must be at "
     "least 1."),
])
def test_a_bad_value_is_refused_by_its_option_before_the_space_is_read(argv, message, capsys,
                                                                       tmp_path):
    argv = [str(tmp_path / "missing.safetensors") if a == "S" else a for a in argv]
    assert cli.main(argv) == 1
    assert message in capsys.readouterr().err


def test_check_value_names_the_option_it_is_given():
    f = InterpolationSettings.__dataclass_fields__["steps"]
    with pytest.raises(SDFReconError, match=r"^setting 'steps' is 0"):
        spec.check_value("steps", 0, f.default, f.metadata)
    with pytest.raises(SDFReconError, match=r"^--steps is 0"):
        spec.check_value("steps", 0, f.default, f.metadata, called="--steps")
    assert isinstance(cli.build_parser(), argparse.ArgumentParser)
