"""The speed suite's rows from repeated runs: medians, ratios and the determinism check, by hand."""

from __future__ import annotations

import pytest

from miner_core.bench.speed import speed_rows


def run(seconds: list[float], f1: list[float], steps: list[int]) -> list[dict]:
    return [{"instance": i, "seconds": s, "f1": f, "steps": n, "chosen": "keypoints"}
            for i, (s, f, n) in enumerate(zip(seconds, f1, steps, strict=True))]  # fmt: skip


def test_medians_of_repeated_runs() -> None:
    prev = [run([40.0, 30.0], [0.8, 0.9], [1800, 1000]), run([50.0, 20.0], [0.8, 0.9], [1800, 1000]),
            run([44.0, 26.0], [0.8, 0.9], [1800, 1000])]  # fmt: skip
    now = [run([20.0, 30.0], [0.81, 0.9], [1000, 1000]), run([22.0, 10.0], [0.81, 0.9], [1000, 1000]),
           run([30.0, 12.0], [0.81, 0.9], [1000, 1000])]  # fmt: skip
    rows = speed_rows(101, "chosen on", prev, now)
    assert [r["seconds_previous"] for r in rows] == [44.0, 26.0]
    assert [r["seconds"] for r in rows] == [22.0, 12.0]
    assert rows[0]["ratio"] == pytest.approx(0.5, abs=1e-3) and rows[1]["ratio"] == pytest.approx(12 / 26, abs=1e-3)
    assert rows[0]["seconds_runs"] == [20.0, 22.0, 30.0] and rows[1]["seconds_previous_runs"] == [30.0, 20.0, 26.0]
    assert rows[0]["f1_change"] == pytest.approx(0.01) and rows[0]["steps"] == 1000
    assert not any(r["repeat_differs"] for r in rows) and rows[0]["world"] == 101


def test_a_run_that_disagrees_is_flagged() -> None:
    prev = [run([40.0], [0.8], [1800]), run([41.0], [0.8], [1600])]
    now = [run([20.0], [0.8], [1000]), run([21.0], [0.8], [1000])]
    assert speed_rows(202, "held out", prev, now)[0]["repeat_differs"]


def test_child_inputs_are_plain_data() -> None:
    """The inputs handed to each tree's process name no project class (a revision with another package
    layout unpickles them), and the twins' cameras rebuild exactly."""
    import pickle

    import numpy as np

    from miner_core.bench.speed import child_input
    from miner_core.geometry.cameras import Camera, intrinsics, look_at
    from miner_core.geometry.init import PerspectiveInit

    R, t = look_at(np.array([0.0, 0.5, 2.5]), np.zeros(3))
    cam = Camera(R, t, intrinsics(60.0, 32, 32), 32, 32)
    tw = PerspectiveInit([cam, cam], np.zeros((4, 3)), np.ones(2), reflected=True)
    d = {"masks": [np.ones((32, 32), bool)] * 2, "W": np.zeros((4, 4)), "inliers": np.ones((2, 4), bool),
         "gt": None, "twins": [tw], "instance": 3, "device": "cpu", "fact": object()}  # fmt: skip
    blob = pickle.dumps(child_input(d))
    assert b"miner_core" not in blob
    back = pickle.loads(blob)
    assert back["instance"] == 3 and back["twins"][0]["reflected"] and not back["twins"][0]["refined"]
    rebuilt = Camera(**back["twins"][0]["cameras"][1])
    np.testing.assert_array_equal(rebuilt.R, cam.R)
    np.testing.assert_array_equal(rebuilt.K, cam.K)
    assert (rebuilt.width, rebuilt.height) == (32, 32)


def test_utilisation_sampler_averages_the_printed_percentages(tmp_path) -> None:
    """A stand-in for nvidia-smi that prints 20, 40, 60, 80, then 80 again: the mean of what it printed."""
    import sys
    import time

    from miner_core.bench.speed import UtilisationSampler

    counter = tmp_path / "n"
    script = tmp_path / "smi.py"
    script.write_text(
        "import pathlib\n"
        f"p = pathlib.Path({str(counter)!r})\n"
        "n = int(p.read_text()) if p.exists() else 0\n"
        "p.write_text(str(n + 1))\n"
        "print(min(20 * (n + 1), 80))\n"
    )
    with UtilisationSampler([sys.executable, str(script)], interval=0.01) as util:
        deadline = time.monotonic() + 60
        while len(util.samples) < 6 and time.monotonic() < deadline:
            time.sleep(0.01)
    assert len(util.samples) >= 6
    n = len(util.samples)
    expected = [min(20.0 * (k + 1), 80.0) for k in range(n)]
    assert util.samples == expected
    assert util.mean == pytest.approx(round(sum(expected) / n, 1))


def test_utilisation_sampler_without_the_command_gives_none() -> None:
    from miner_core.bench.speed import UtilisationSampler

    with UtilisationSampler(["/nonexistent/nvidia-smi"], interval=0.01) as util:
        pass
    assert util.mean is None and util.samples == []
