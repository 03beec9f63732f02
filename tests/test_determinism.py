"""Every simulated scene is a pure function of (seed, scene index, config), whatever the process
simulated before it, and a dataset build killed and resumed in other processes gives the same
bytes as one uninterrupted build, also when intersection and urban scenes are mixed (highway-env's
intersection changes its vehicles' class attributes for the whole process)."""

import dataclasses
import hashlib
import json
import os
import pathlib
import signal
import subprocess
import sys
import time

import pytest
from conftest import TINY

from dogm_jax.sim.scene import SimSource, draw_recipe
from dogm_jax.sim.traffic import SCENE_TYPES, TrafficConfig, simulate_traffic

REPO = pathlib.Path(__file__).parent.parent


def record_digest(scene_type: str, seed: int = 3) -> str:
    r = simulate_traffic(TrafficConfig(scene_type=scene_type, duration_s=3.0, seed=seed))
    return hashlib.sha256(b"".join(a.tobytes() for a in (r.box, r.speed, r.present, r.ego_box, r.ego_speed))).hexdigest()


def run_python(code: str, timeout=600) -> str:
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, timeout=timeout,
                         env=dict(os.environ, JAX_PLATFORMS="cpu"))
    assert out.returncode == 0, out.stderr[-3000:]
    return out.stdout.strip().splitlines()[-1]


@pytest.mark.slow
def test_a_scene_is_the_same_first_after_any_other_type_and_in_a_fresh_process():
    fresh = run_python("from test_determinism import record_digest; print(record_digest('urban'))".replace(
        "from test_determinism", "import sys; sys.path.insert(0, 'tests'); from test_determinism"))
    from highway_env.vehicle.behavior import IDMVehicle

    pristine = (IDMVehicle.DISTANCE_WANTED, IDMVehicle.COMFORT_ACC_MAX, IDMVehicle.COMFORT_ACC_MIN)
    assert record_digest("urban") == fresh
    for other in SCENE_TYPES:
        record_digest(other)
        assert (IDMVehicle.DISTANCE_WANTED, IDMVehicle.COMFORT_ACC_MAX, IDMVehicle.COMFORT_ACC_MIN) == pristine, other
        assert record_digest("urban") == fresh, f"urban after {other}"
    # And the intersection itself, after the others, is what it is first.
    intersection_fresh = run_python("import sys; sys.path.insert(0, 'tests'); from test_determinism import record_digest; "
                                    "print(record_digest('intersection'))")
    assert record_digest("intersection") == intersection_fresh


def mixed_config():
    """TINY with one scene per shard, and an intersection scene followed by an urban one."""
    sim = dataclasses.replace(TINY.sim, scene_types=("urban", "intersection"))
    for seed in range(50):
        source = SimSource(4, seed, sim)
        types = [draw_recipe(sim, source.scene_seed(n)).traffic.scene_type for n in source.scene_names()]
        if types[:3] == ["urban", "intersection", "urban"]:
            return dataclasses.replace(TINY, sim=sim, seed=seed, num_train_scenes=3, num_val_scenes=1, scenes_per_shard=1)
    raise AssertionError("no seed below 50 gives urban, intersection, urban")


BUILD = """
import dataclasses, json, sys
sys.path.insert(0, "tests")
from test_determinism import mixed_config
from dogm_jax.data.build import build_dataset
build_dataset(mixed_config(), sys.argv[1], progress=lambda line: print(line, flush=True))
print("done")
"""


def file_digests(root: pathlib.Path) -> dict:
    manifest = json.loads((root / "manifest.json").read_text())
    return {(split, shard["name"], name): info["sha256"] for split, s in manifest["splits"].items()
            for shard in s["shards"] for name, info in shard["files"].items()}


@pytest.mark.slow
def test_a_build_killed_and_resumed_with_mixed_scene_types_is_byte_identical(tmp_path):
    whole, parts = tmp_path / "whole", tmp_path / "parts"
    subprocess.run([sys.executable, "-c", BUILD, str(whole)], check=True, cwd=REPO, capture_output=True, timeout=600)
    # Killed (SIGKILL) as soon as the intersection scene's shard is complete: the urban scene after
    # it is then simulated first in a fresh process.
    process = subprocess.Popen([sys.executable, "-c", BUILD, str(parts)], cwd=REPO, stdout=subprocess.PIPE,
                               stderr=subprocess.DEVNULL)
    deadline = time.time() + 600
    while not (parts / "train" / "shard-00001" / "meta.json").exists() and time.time() < deadline:
        time.sleep(0.02)
    process.send_signal(signal.SIGKILL)
    process.wait()
    assert not (parts / "manifest.json").exists() and not (parts / "train" / "shard-00002" / "meta.json").exists()
    subprocess.run([sys.executable, "-c", BUILD, str(parts)], check=True, cwd=REPO, capture_output=True, timeout=600)
    assert file_digests(parts) == file_digests(whole)
    assert (parts / "manifest.json").read_bytes() == (whole / "manifest.json").read_bytes()
