"""`reach-stack render` and `reach-stack bench env` through reach_stack.cli.main."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from reach_stack.cli import main


def _run(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out = capsys.readouterr()
    return code, out.out, out.err


def test_render_with_zoom_adds_the_window_around_the_target_between_them(capsys, tmp_path):
    path = tmp_path / "zoomed.png"
    code, out, _ = _run(capsys, "render", "--rig", "stand-v1", "--zoom", "4", "--seed", "3", "-o", str(path))
    assert code == 0 and "4x window" in out
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR).astype(int)
    side = bgr.shape[0]
    assert bgr.shape[1] == 3 * side
    wide, window = bgr[:, :side, 0], bgr[:, side:2 * side, 0]
    assert window.std() > 5
    def ball(view):  # the stand-v1 ball and post render light grey (the sky behind the floor is 255)
        return np.count_nonzero((view > 190) & (view < 250))

    assert ball(window) > 8 * ball(wide) > 0  # it fills far more of the window than of the frame


@pytest.mark.parametrize("robot", ["puma560", "rv6sl"])
def test_render_writes_a_png_of_the_policy_input_and_a_colour_view(capsys, tmp_path, robot):
    path = tmp_path / "sub" / "view.png"
    code, out, _ = _run(capsys, "render", "--robot", robot, "-o", str(path))
    assert code == 0 and str(path) in out
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert bgr is not None, "not a readable image"
    h, w, _ = bgr.shape
    assert h >= 84 and w == 2 * h  # two square panels side by side
    gray, colour = bgr[:, : w // 2].astype(int), bgr[:, w // 2 :].astype(int)
    assert np.all(gray[..., 0] == gray[..., 1]) and np.all(gray[..., 1] == gray[..., 2])
    assert gray.std() > 5 and colour.std() > 5  # a picture, not a constant
    assert np.any(colour[..., 0] != colour[..., 2])  # in colour
    b, g, r = colour[..., 0], colour[..., 1], colour[..., 2]
    assert np.count_nonzero((r > 150) & (g > 140) & (b < 100)) > 20  # the yellow target is in view


def test_render_with_the_same_seed_writes_the_same_picture_and_another_seed_differs(capsys, tmp_path):
    paths = [tmp_path / f"{name}.png" for name in ("a", "b", "c")]
    for path, seed in zip(paths, ("1", "1", "2"), strict=True):
        assert _run(capsys, "render", "--seed", seed, "-o", str(path))[0] == 0
    a, b, c = (cv2.imread(str(p)) for p in paths)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


@pytest.mark.parametrize(
    ("argv", "expected"),
    [(["--robot", "nope"], ["nope", "puma560", "rv6sl"]), (["--targets", "nope"], ["fixed", "lattice", "random"])],
)
def test_render_with_a_bad_name_says_which_names_are_valid(capsys, tmp_path, argv, expected):
    path = tmp_path / "view.png"
    code, _, err = _run(capsys, "render", *argv, "-o", str(path))
    assert code == 1 and err.startswith("error:")
    for word in expected:
        assert word in err
    assert not path.exists()


def test_bench_env_prints_json_with_both_throughputs(capsys):
    code, out, _ = _run(capsys, "bench", "env", "--steps", "200", "--envs", "2", "--json")
    assert code == 0
    result = json.loads(out)
    assert result["robot"] == "puma560" and result["steps"] == 200
    assert result["single_process_steps_per_s"] > 0
    assert result["2_processes_steps_per_s"] > 0


@pytest.mark.parametrize("argv, fragment", [
    (["eval", "--seed", "-5"], "--seed: must be an integer >= 0"),
    (["deploy", "--record", "-1"], "--record: must be an integer >= 0"),
    (["deploy", "--link-scale", "nan"], "--link-scale: must be finite"),
    (["train", "--stop-at-success", "7"], "--stop-at-success: must be in (0, 1]"),
    (["calibrate", "camera", "--sim", "--width", "-5"], "--width: must be a positive integer"),
    (["mock-arm", "--duration", "-1"], "--duration: must be > 0"),
    (["mock-arm", "--rt-priority", "0"], "--rt-priority: must be a SCHED_FIFO priority 1..99"),
    (["mock-arm", "--rt-priority", "100"], "--rt-priority: must be a SCHED_FIFO priority 1..99"),
])
def test_invalid_flag_values_are_refused_with_what_is_valid(argv, fragment, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    assert exit_info.value.code == 2
    assert fragment in capsys.readouterr().err


def test_an_unwritable_output_path_is_an_error_message_not_a_traceback(capsys):
    assert main(["robots", "urdf", "puma560", "-o", "/proc/no-such-dir/x.urdf"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("error: cannot access") and "Traceback" not in err
