"""The noise target through Blender's pipeline (issue 18 item 5): a .blend saved with the
Kaustika panel's *Noise Target* set renders until the film's estimated relMSE reaches it,
and ``kaustika render --stats`` reports the estimate and the rule that stopped the render.
The stopped image is checked against Cycles on the same file (the cached 1024-sample
references of tests/blender/test_cornell.py): its relMSE, less the references' own noise,
is within 1.5x of the target."""
import json
import os

import numpy as np
import pytest

import stats as S

TARGET = 0.05
REF_SPP = 1024
REF_SEEDS = (1, 2)     # the references test_cornell.py renders (cached)


def _render(argv):
    from kaustika.engine import cli
    return cli.main(argv)


def _blend_with_target(scenes, tmp_path, target):
    """scenes/cornell.blend with the property set in the panel's settings, saved as a copy."""
    import bpy
    from kaustika.engine import batch
    from kaustika.engine.properties import set_setting
    scene = batch.open_blend(os.path.join(scenes, "cornell.blend"))
    for name, value in (("algorithm", "pt"), ("passes", 4096), ("time_limit", 0.0), ("seed", 5),
                        ("noise_target", target)):
        set_setting(scene, name, value)
    path = str(tmp_path / "cornell_noise_target.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path, copy=True)
    return path


def test_a_saved_noise_target_stops_the_render_and_the_stats_say_so(scenes, tmp_path, cycles_reference):
    from kaustika.engine import batch
    blend = _blend_with_target(scenes, tmp_path, TARGET)
    out, stats_path = str(tmp_path / "noise.exr"), str(tmp_path / "noise.json")
    assert _render(["render", blend, "-o", out, "--stats", stats_path]) == 0
    with open(stats_path) as f:
        st = json.load(f)
    assert st["settings"]["noise_target"] == pytest.approx(TARGET)   # a float32 property
    assert st["stopped_by"] == "noise_target", st
    assert st["noise_estimate"] <= st["settings"]["noise_target"]
    assert 8 <= st["passes"] < 4096
    image = batch.read_image(out)
    refs = [cycles_reference("cornell", REF_SPP, s) for s in REF_SEEDS]
    reference = np.mean(refs, axis=0)
    # The two references' own noise in their mean: Var = pair variance / 2 per pixel.
    reference_noise = float(np.mean(S.pair_variance(*refs) / 2 / (S.rgb(reference) ** 2 + S.EPS)))
    measured = S.relmse(image, reference) - reference_noise
    print(f"{st['passes']} passes, estimate {st['noise_estimate']:.4f}, measured against Cycles {measured:.4f} "
          f"(references' noise {reference_noise:.2g}), target {TARGET}")
    assert TARGET / 1.5 <= measured <= 1.5 * TARGET


def test_the_flag_overrides_the_file_and_a_negative_target_is_refused(scenes, tmp_path, capsys):
    out, stats_path = str(tmp_path / "flag.exr"), str(tmp_path / "flag.json")
    assert _render(["render", os.path.join(scenes, "cornell.blend"), "-o", out, "--algorithm", "pt",
                    "--passes", "12", "--resolution", "16x16", "--noise-target", "1000",
                    "--stats", stats_path]) == 0
    with open(stats_path) as f:
        st = json.load(f)
    assert st["stopped_by"] == "noise_target" and st["passes"] == 8 and st["noise_estimate"] is not None
    capsys.readouterr()
    assert _render(["render", os.path.join(scenes, "cornell.blend"), "-o", out, "--noise-target", "-0.1"]) == 2
    assert "noise_target" in capsys.readouterr().err


def test_kaustika_report_renders_its_budgets_whatever_target_the_file_sets(scenes, tmp_path):
    """The report measures error at equal time: a noise target saved in the file must not
    cut its renders short (engine/report.py sets it to 0, as it turns denoising off)."""
    from kaustika.engine import report
    blend = _blend_with_target(scenes, tmp_path, 1000.0)     # met at the first check
    config = report.ReportConfig(scene=blend, out_dir=str(tmp_path), resolution=(16, 16))
    _, st, _ = report.render_kaustika(config, "pt", 0.5, 1, str(tmp_path / "budget.exr"))
    assert st["settings"]["noise_target"] == 0.0
    assert st["stopped_by"] == "time" and st["passes"] > 8, (st["stopped_by"], st["passes"])
