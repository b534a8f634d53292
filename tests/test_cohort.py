"""Cohorts: population draws, vmap over eyes, sharding over two (forced) CPU devices."""

import json
import os
import pathlib
import subprocess
import sys

import jax
import numpy as np
import pytest

from vrr_jax.cohort import draw_population

HERE = pathlib.Path(__file__).resolve().parent


@pytest.fixture
def population(tmp_path):
    """A small population file in the Thibos-2002 format (synthetic: mean + a known covariance)."""
    j = 10
    mean = np.zeros(j)
    mean[4] = 0.1
    sd = np.linspace(0.2, 0.02, j)
    path = tmp_path / "pop.json"
    path.write_text(json.dumps({"pupil_diameter_mm": 6.0, "mean": mean.tolist(), "cov": np.diag(sd**2).tolist()}))
    return path, mean, sd


def test_population_draws_follow_the_file_statistics(population):
    path, mean, sd = population
    eyes = draw_population(path, 4000, key=jax.random.key(0))
    z = np.asarray(eyes.zernike_um)
    assert z.shape == (4000, 10) and eyes.pupil_diameter_mm == 6.0
    assert np.all(z[:, :3] == 0)  # piston and tilt zeroed
    assert np.all(np.abs(z[:, 3:].mean(0) - mean[3:]) < 4 * sd[3:] / np.sqrt(4000))
    np.testing.assert_allclose(z[:, 3:].std(0), sd[3:], rtol=0.06)
    again = draw_population(path, 4000, key=jax.random.key(0))
    np.testing.assert_array_equal(np.asarray(again.zernike_um), z)  # reproducible from the key
    with pytest.raises(ValueError, match="5.0 mm"):
        draw_population(path, 3, key=jax.random.key(0), pupil_diameter_mm=5.0)


def test_sharded_cohort_equals_unsharded_and_per_eye_renders(population):
    path, _, _ = population
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu")
    out = subprocess.run([sys.executable, str(HERE / "scripts" / "cohort_sharded.py"), str(path)], env=env,
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    values = dict(line.split() for line in out.stdout.splitlines() if line.startswith(("max_", "spread")))
    assert float(values["max_diff_sharded_vs_single"]) < 1e-6
    assert float(values["max_diff_single_vs_loop"]) < 1e-5
    assert float(values["spread_between_eyes"]) > 1e-3  # the eyes differ, so the comparison means something
