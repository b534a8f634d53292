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


def test_cohort_methods_are_defined_per_eye_and_an_eye_is_one_eye(population):
    import jax.numpy as jnp

    import vrr_jax as vrr
    from vrr_jax.cohort import Cohort

    path, _, _ = population
    eyes = draw_population(path, 3, key=jax.random.key(2))
    assert isinstance(eyes, Cohort) and len(eyes) == 3 and eyes.n_max == vrr.Eye(eyes.zernike_um[0]).n_max
    second = eyes[1]
    assert isinstance(second, vrr.Eye) and second.pupil_diameter_mm == 6.0
    np.testing.assert_array_equal(np.asarray(second.zernike_um), np.asarray(eyes.zernike_um[1]))
    assert [r.sphere for r in eyes.refraction()] == [e.refraction().sphere for e in eyes]  # one per eye
    assert [r.total_um for r in eyes.rms()] == pytest.approx([vrr.Eye(z).rms().total_um for z in eyes.zernike_um])
    np.testing.assert_allclose(np.asarray(eyes.mirrored().zernike_um[2]), np.asarray(eyes[2].mirrored().zernike_um))
    assert Cohort.of(list(eyes)) == eyes
    with pytest.raises(ValueError, match="1-D vector.*Cohort"):
        vrr.Eye(jnp.zeros((3, 6)))
    with pytest.raises(ValueError, match=r"\[N, J\]"):
        Cohort(jnp.zeros(6))
    with pytest.raises(ValueError, match="same pupil"):
        Cohort.of([vrr.preset("keratoconus"), vrr.preset("keratoconus").with_pupil(5.0)])


def test_builtin_population_is_the_published_summary():
    """The built-in prior (vrr_jax.population) is the Indiana study's 6 mm means and SDs: checked
    against the study's own statistics file where it is at hand (../shared, developers only), and
    it is accepted wherever a population file is (draws, priors, configs)."""
    from vrr_jax.config import load_config
    from vrr_jax.io import read_population_statistics
    from vrr_jax.population import BUILTIN_POPULATION
    from vrr_jax.posterior import population_prior

    mean, cov, pupil = read_population_statistics(BUILTIN_POPULATION)
    sd = np.sqrt(np.diag(cov))
    assert pupil == 6.0 and mean.shape == (15,) and np.all(mean[:3] == 0) and np.all(sd[3:] > 0)
    study = HERE.parent.parent / "shared" / "data" / "thibos2002" / "thibos2002_pupil6mm.json"
    if study.is_file():
        data = json.loads(study.read_text())
        np.testing.assert_allclose(mean[3:], np.asarray(data["mean"])[3:15], atol=5e-4)
        np.testing.assert_allclose(sd[3:], np.asarray(data["sd"])[3:15], atol=5e-4)
    eyes = draw_population(BUILTIN_POPULATION, 4000, key=jax.random.key(1))
    z = np.asarray(eyes.zernike_um)
    assert eyes.pupil_diameter_mm == 6.0 and np.all(z[:, :3] == 0)
    assert np.all(np.abs(z[:, 3:].mean(0) - mean[3:]) < 4 * sd[3:] / np.sqrt(4000))
    prior = population_prior(BUILTIN_POPULATION, pupil_diameter_mm=6.0)
    np.testing.assert_array_equal(prior.mean_um, mean[3:])
    with pytest.raises(ValueError, match="6.0 mm pupil, not 4.0 mm"):
        population_prior(BUILTIN_POPULATION, pupil_diameter_mm=4.0)
    with pytest.raises(ValueError, match="unknown built-in population"):
        read_population_statistics("builtin:indiana-7mm")
    cfg = load_config({"eye": {"population": BUILTIN_POPULATION, "population_size": 2},
                       "sampling": {"prior": BUILTIN_POPULATION}})
    assert cfg.eye.population == BUILTIN_POPULATION
    with pytest.raises(ValueError, match="eye.population: unknown built-in"):
        load_config({"eye": {"population": "builtin:indiana-7mm"}})


def test_the_unmodelled_orders_are_the_studys_fifth_and_sixth_orders_at_any_smaller_pupil():
    """unmodelled_orders_covariance: at 6 mm the second moment (mean² + SD²) of the study's j = 15…27
    (its own file where at hand); over a smaller pupil (scale s = R′/R) a mode of order n keeps only
    its own order (nothing above order 6 is in the table to leak down), scaled by sⁿ: the block is
    S M S with S = diag(sⁿ) (Schwiegerling 2002). Empty where the table has no orders left."""
    from vrr_jax.population import unmodelled_orders_covariance
    from vrr_jax.zernike import nm_from_osa

    m6 = unmodelled_orders_covariance(4, 2, 6.0)
    assert m6.shape == (13, 13) and np.allclose(m6, m6.T)
    study = HERE.parent.parent / "shared" / "data" / "thibos2002" / "thibos2002_pupil6mm.json"
    if study.is_file():
        data = json.loads(study.read_text())
        mean, sd = np.asarray(data["mean"])[15:28], np.asarray(data["sd"])[15:28]
        np.testing.assert_allclose(np.sqrt(np.diag(m6)), np.sqrt(sd**2 + mean**2), atol=1e-3)  # rounded to 0.001
        off = ~np.eye(13, dtype=bool)
        np.testing.assert_allclose(m6[off], np.outer(mean, mean)[off], atol=1e-5)
    s = 4.0 / 6.0
    scale = np.array([s ** nm_from_osa(j)[0] for j in range(15, 28)])
    np.testing.assert_allclose(unmodelled_orders_covariance(4, 2, 4.0), m6 * np.outer(scale, scale), rtol=1e-9,
                               atol=1e-15)
    np.testing.assert_allclose(unmodelled_orders_covariance(5, 2, 6.0), m6[6:, 6:])  # order 6 only
    assert unmodelled_orders_covariance(6, 2, 6.0).shape == (0, 0)
    np.testing.assert_array_equal(unmodelled_orders_covariance(4, 2, 7.0), m6)  # larger: the 6 mm table
