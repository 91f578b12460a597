"""ravla_ur5e.pixels: the segmentation count of a task's focus objects."""

import json

import numpy as np

from ravla_ur5e.pixels import focus_pixels, main, measure


def test_a_small_object_covers_few_pixels_and_a_fixture_many_and_both_scale_with_the_image(emb):
    env = emb.make_env("throw-trash", 100000)
    try:
        env.reset()
        counts = focus_pixels(env, ("trash", "red_bin"), "agentview")
        trash, bin_ = counts["trash"], counts["red_bin"]
        # the segmentation render is of the same scene the camera sees: the trash's pixels are white
        img = env.render("agentview")
    finally:
        env.close()
    assert 0 < trash < bin_ / 5
    assert np.sum(img.min(-1) > 200) >= trash // 3  # the white cylinder is visible in the RGB render
    rows = {(r["body"], r["camera"]): r for r in measure(["throw-trash"], 128, 64, 4, seeds=1)}
    big = rows[("trash", "agentview")]
    assert big["pixels"] > 3 * trash  # 128 px instead of 64: four times the area
    assert big["pixels_at_resize"] == round(big["pixels"] * (64 / 128) ** 2, 1)
    assert big["token_share"] == round(big["pixels_at_resize"] / 16**2, 4)


def test_the_command_prints_one_json_line_and_refuses_an_unknown_task(capsys):
    main(["--tasks", "press-pedal", "--image-size", "64", "--seeds", "1"])
    out = capsys.readouterr().out.strip().splitlines()
    record = json.loads(out[-1])
    assert {r["body"] for r in record["rows"]} == {"can"} and record["image_size"] == 64
    try:
        main(["--tasks", "no-such-task"])
    except SystemExit as exc:
        assert exc.code == 2
    else:
        raise AssertionError("an unknown task must exit non-zero")
    assert "unknown task(s) no-such-task" in capsys.readouterr().err
