"""Sensor noise: statistics match the configuration, seeding is reproducible, noise-free mode is exact."""

import numpy as np
import pytest

from lmpcc.sim import (
    SIGNALS,
    ActuatorCommand,
    ChannelNoise,
    DoubleTrackParams,
    DoubleTrackPlant,
    PlantInitialState,
    SensorParams,
    Sensors,
)

TRUTH = {n: float(i) * 10.0 for i, n in enumerate(SIGNALS)}


def draw(sensors, n, dt=0.05):
    return np.array([[getattr(sensors.noisy(k * dt, TRUTH), s) for s in SIGNALS] for k in range(n)])


def test_defaults_follow_the_reference():
    """vehicle-mpcc.md §5: bearings with outliers, gyro with 1 % outliers, a GNSS-aided INS whose velocity
    error is small, correlated and free of isolated outliers."""
    p = SensorParams()
    assert p.fy_front.sigma == 150.0 and p.fy_rear.sigma == 150.0
    for n in ("fy_front", "fy_rear"):
        c = p.channel(n)
        assert c.outlier_prob == 0.05 and (c.outlier_min, c.outlier_max) == (5.0, 15.0)
    assert p.r.sigma == 0.005 and p.r.outlier_prob == 0.01
    assert p.vx.sigma == 0.05 and p.vx.outlier_prob == 0.0
    assert p.vy.sigma == 0.014 and p.vy.outlier_prob == 0.0 and p.vy.correlation_time > 0.0
    assert p.ax.sigma == p.ay.sigma == 0.05
    assert p.X.sigma == p.Y.sigma == 0.02 and p.psi.sigma == pytest.approx(np.radians(0.1))


def test_correlated_channel_is_gauss_markov():
    tau, dt, n = 0.5, 0.05, 8000
    cfg = SensorParams(vy=ChannelNoise(sigma=0.014, correlation_time=tau), seed=2)
    e = draw(Sensors(cfg), n, dt)[:, SIGNALS.index("vy")] - TRUTH["vy"]
    assert e.std() == pytest.approx(0.014, rel=0.15)  # stationary std (n / (2 tau / dt) ~ 400 samples)
    lag1 = np.corrcoef(e[:-1], e[1:])[0, 1]
    assert lag1 == pytest.approx(np.exp(-dt / tau), abs=0.02)
    lag10 = np.corrcoef(e[:-10], e[10:])[0, 1]
    assert lag10 == pytest.approx(np.exp(-10 * dt / tau), abs=0.05)
    # no isolated outliers
    assert np.abs(e).max() < 5 * 0.014


def test_sensor_file_changes_only_what_it_names(tmp_path):
    from lmpcc.sim import load_sensor_params

    f = tmp_path / "sensors.toml"
    f.write_text("seed = 4\n[fy_front]\noutlier_prob = 0.2\n[vy]\ncorrelation_time = 2.0\n")
    p = load_sensor_params(f)
    assert p.seed == 4 and p.fy_front.outlier_prob == 0.2 and p.fy_front.sigma == 150.0
    assert p.vy.correlation_time == 2.0 and p.vy.sigma == 0.014 and p.fy_rear == SensorParams().fy_rear
    bad = tmp_path / "bad.yaml"
    bad.write_text("gyro:\n  sigma: 1.0\n")
    with pytest.raises(ValueError, match="unknown channel.*gyro"):
        load_sensor_params(bad)
    bad.write_text("r:\n  sigmaa: 1.0\n")
    with pytest.raises(ValueError, match="sigmaa"):
        load_sensor_params(bad)
    bad.write_text("r:\n  sigma: -1.0\n")
    with pytest.raises(ValueError, match="sigma"):
        load_sensor_params(bad)


def test_gaussian_noise_and_bias_statistics():
    n = 6000
    cfg = SensorParams(
        vy=ChannelNoise(sigma=0.05, bias=0.02),
        r=ChannelNoise(sigma=0.005, bias=-0.001),
        fy_front=ChannelNoise(sigma=150.0, bias=40.0),
        seed=3,
    )
    samples = draw(Sensors(cfg), n)
    for name in ("vy", "r", "fy_front"):
        c = cfg.channel(name)
        e = samples[:, SIGNALS.index(name)] - TRUTH[name]
        # mean within 4 standard errors, std within 4 % (4.4 standard errors at n = 6000)
        assert abs(e.mean() - c.bias) < 4 * c.sigma / np.sqrt(n)
        assert e.std() == pytest.approx(c.sigma, rel=0.04)
    # exact channels stay exact
    assert np.all(samples[:, SIGNALS.index("delta")] == TRUTH["delta"])


def test_outlier_rate_and_magnitude():
    n = 6000
    cfg = SensorParams(fy_rear=ChannelNoise(sigma=100.0, outlier_prob=0.05, outlier_min=5.0, outlier_max=15.0), seed=11)
    e = (draw(Sensors(cfg), n)[:, SIGNALS.index("fy_rear")] - TRUTH["fy_rear"]) / 100.0
    big = np.abs(e) > 4.0  # Gaussian part alone exceeds 4 sigma with probability 6e-5
    rate = big.mean()
    assert abs(rate - 0.05) < 4 * np.sqrt(0.05 * 0.95 / n)
    assert np.abs(e).max() < 15.0 + 4.5
    assert 0.35 < (e[big] > 0).mean() < 0.65  # random sign
    # magnitudes spread over 5..15 sigma (uniform, plus the Gaussian part)
    assert np.median(np.abs(e[big])) == pytest.approx(10.0, abs=0.8)
    # inliers are Gaussian with the configured sigma
    assert e[~big].std() == pytest.approx(1.0, rel=0.04)


def test_seeding_is_reproducible_and_independent_between_channels():
    a = draw(Sensors(SensorParams(seed=5)), 200)
    b = draw(Sensors(SensorParams(seed=5)), 200)
    c = draw(Sensors(SensorParams(seed=6)), 200)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    s = Sensors(SensorParams(seed=5))
    first = draw(s, 50)
    s.reset()
    np.testing.assert_array_equal(draw(s, 50), first)
    ia, ib = SIGNALS.index("vx"), SIGNALS.index("vy")
    corr = np.corrcoef(a[:, ia] - TRUTH["vx"], a[:, ib] - TRUTH["vy"])[0, 1]
    assert abs(corr) < 0.25


def test_plant_measurements_noise_free_and_noisy_reproducible():
    clean = DoubleTrackPlant(DoubleTrackParams(sensors=SensorParams.noise_free()))
    clean.reset(PlantInitialState(vx=20.0))
    m = clean.step(ActuatorCommand(0.05, 0.0, 500.0), 0.2)
    tr = clean.true_state()
    for n in SIGNALS:
        assert getattr(m, n) == getattr(tr, n)
    runs = []
    for _ in range(2):
        p = DoubleTrackPlant(DoubleTrackParams(sensors=SensorParams(seed=42)))
        p.reset(PlantInitialState(vx=20.0))
        runs.append([p.step(ActuatorCommand(0.05, 0.0, 500.0), 0.05).as_dict() for _ in range(4)])
    assert runs[0] == runs[1]
    p.reset(PlantInitialState(vx=20.0), seed=43)
    other = [p.step(ActuatorCommand(0.05, 0.0, 500.0), 0.05).as_dict() for _ in range(4)]
    assert other != runs[0]
    # the noise is about the truth: the measured lateral force is within a few sigma (or an outlier)
    assert abs(other[-1]["fy_front"] - p.true_state().fy_front) < 20 * 150.0


def test_validation():
    with pytest.raises(ValueError, match="ChannelNoise.sigma"):
        ChannelNoise(sigma=-1.0)
    with pytest.raises(ValueError, match="outlier_prob"):
        ChannelNoise(outlier_prob=1.5)
    with pytest.raises(ValueError, match="outlier_max"):
        ChannelNoise(outlier_min=10.0, outlier_max=5.0)
    with pytest.raises(ValueError, match="SensorParams.seed"):
        SensorParams(seed=-1)
    with pytest.raises(ValueError, match="seed"):
        Sensors().reset(seed=1.5)
