"""IMU noise figures for GTSAM's preintegration: EuRoC's, the simulator's and a real phone's.

All figures are continuous-time densities, which is what
``gtsam.PreintegrationCombinedParams`` takes (it divides white noise by ``dt`` and multiplies
bias walks by ``dt`` itself): white noise in rad/s/sqrt(Hz) and m/s^2/sqrt(Hz), bias random
walks in rad/s^2/sqrt(Hz) and m/s^3/sqrt(Hz).

**EuRoC** (``EUROC_ADIS16448``): the ADIS16448 figures EuRoC documents for its VI-sensor, as
they are: the part on a bench. **On the MAV** (``EUROC_IN_FLIGHT``) the rotors shake it far
beyond them: the white noise measured on V1_01's own samples (:func:`white_noise_density`, second
differences at 200 Hz, which cancel the flight's smooth motion) is, per axis, gyro
1.1/3.9/2.1e-3 rad/s/sqrt(Hz) and accelerometer 0.096/0.044/0.071 m/s^2/sqrt(Hz) over 30-60 s
(7-23x and 22-48x the datasheet; 0.7/1.7/0.7e-3 and 0.035/0.015/0.014 already while it stands with
its rotors running). Vibration at tens of Hz is motion that 10 Hz keyframes cannot follow, so
for the preintegration it is noise. ``groundtruth_state.csv``'s biases move faster than the
datasheet's walks too: increments over 0.5-10 s give 2-9e-5 rad/s^2/sqrt(Hz) and
0.007-0.02 m/s^3/sqrt(Hz). With the datasheet figures the smoother trusts a shaking
accelerometer to 2e-3 and bends its rotations to explain it: from *exact* relative poses
(claiming 1 cm, 0.5 deg) the gyro bias about the vertical ends 0.008 rad/s off; with the
measured figures 0.0006.

**Simulator** (``SIM_PHONE``): what :class:`iloco.sim.imu.ImuNoise` draws, twice EuRoC's; the
simulation has no unmodelled effects, so the estimator may use exactly the truth. With the
session option ``gyro_residual`` (``SIM_PHONE_RESIDUAL``) its
CoreMotion ``rotationRate`` keeps a residual of the bias, per axis a constant (sigma 5e-4 rad/s)
and a Gauss-Markov process (sigma 1.2e-3 rad/s, 1 s), measured on a real recording (see
:mod:`iloco.sim.imu`): ``corrected_gyro_bias_sigma`` is their sum in quadrature, 1.3e-3, and
``corrected_gyro_bias_walk`` (the bias walk for the app's corrected rate only) the walk that the
Gauss-Markov part is over short spans, ``sigma * sqrt(2 / tau)`` = 1.7e-3 rad/s^2/sqrt(Hz).
A walk alone wanders without bound (1.7e-3 x sqrt(60 s) = 1.3e-2 rad/s in a minute, ten times
what the residual ever reaches), so the VO's errors could drag the bias anywhere;
``corrected_gyro_tau`` gives each keyframe's bias a prior about zero that, with the walk, makes
the chain the Gauss-Markov process itself (:func:`gauss_markov_node_sigma`). The real phone's
corrected rate (``IPHONE``) takes the same walk and correlation time, measured on the real
recording, about its own looser sigma.

**Real iPhone** (``IPHONE``): phones carry consumer MEMS parts of the Bosch BMI / TDK ICM
class. Their datasheets give, in order of magnitude: gyro noise density 0.003-0.008 deg/s/sqrt(Hz)
(BMI160: 0.007, BMI270: 0.008, ICM-42688-P: 0.0028), i.e. 0.5-1.4e-4 rad/s/sqrt(Hz), and
accelerometer noise density 70-180 ug/sqrt(Hz) (ICM-42688-P: 70, BMI270: 160, BMI160: 180),
i.e. 0.7-1.8e-3 m/s^2/sqrt(Hz). Datasheets give no bias random walk, only zero-rate offsets
(about +-0.5 deg/s, +-40 mg) and temperature drifts (about 0.015 deg/s/K, 0.2-1 mg/K), which
over a minute of a warming phone amount to walks of a few 1e-5 rad/s^2/sqrt(Hz) and a few
1e-3 m/s^3/sqrt(Hz). We **inflate** all of them (white noise about 8x, walks about 3x)
for what the model leaves out: uncalibrated scale factors and axis misalignment (0.5-1 %,
i.e. 5-10 mrad/s at 1 rad/s of hand motion, correlated with the motion), vibration,
CoreMotion's filtering and resampling, stamp jitter of the app's timer, and, for
``userAcceleration``, the error of CoreMotion's gravity estimate (1 deg of tilt error reads
as 0.17 m/s^2 of acceleration, slowly varying: an accelerometer bias walk in all but name).
Figures that are too small make the smoother trust the IMU over the camera and bend the
trajectory in turns; too large only costs some of the IMU's smoothing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import gtsam
import numpy as np
from numpy.typing import ArrayLike, NDArray

from iloco.geometry import STANDARD_GRAVITY

FloatArray = NDArray[np.float64]


def white_noise_density(values: ArrayLike, rate: float) -> FloatArray:
    """Per-axis white-noise density of samples at ``rate`` Hz, motion left out.

    The second difference ``x[k] - 2 x[k+1] + x[k+2]`` cancels any motion that is smooth over
    three samples and has variance ``6 sigma^2`` for white noise of ``sigma`` per sample; the
    density is ``sigma / sqrt(rate)``.
    """
    x = np.asarray(values, dtype=float)
    if x.ndim != 2 or x.shape[0] < 3:
        raise ValueError(f"need (N>=3, axes) samples, got {x.shape}")
    if not rate > 0:
        raise ValueError(f"rate must be positive, got {rate}")
    second = x[:-2] - 2.0 * x[1:-1] + x[2:]
    return np.sqrt(np.mean(second**2, axis=0) / 6.0) / np.sqrt(rate)


def gauss_markov_node_sigma(sigma: float, tau: float, dt: float) -> float:
    """Sigma of the prior about zero that each node of a random-walk chain needs for the chain
    to be a stationary Gauss-Markov process (stationary ``sigma``, correlation time ``tau``,
    nodes ``dt`` apart).

    The process's transition ``b_k = a b_{k-1} + w``, ``a = exp(-dt / tau)``,
    ``var(w) = sigma^2 (1 - a^2)``, has the cost ``(b_k - a b_{k-1})^2 / var(w)`` =
    ``a (b_k - b_{k-1})^2 / var(w)`` (a walk of variance ``sigma^2 (1 - a^2) / a``: over short
    ``dt`` a walk of density ``sigma sqrt(2 / tau)``) plus ``(1 - a) b_k^2 / var(w)`` minus
    ``a (1 - a) b_{k-1}^2 / var(w)``. With equal spacing the node's own two terms leave a prior
    of variance ``sigma^2 (1 + a) / (1 - a)``; the newest node, whose next interval is not
    known yet, is left a little looser than the process (never tighter).
    """
    if not (sigma > 0 and tau > 0 and dt > 0):
        raise ValueError(f"need sigma, tau, dt > 0; got {sigma}, {tau}, {dt}")
    a = math.exp(-dt / tau)
    return sigma * math.sqrt((1.0 + a) / -math.expm1(-dt / tau))


@dataclass(frozen=True)
class ImuParams:
    """Continuous-time noise densities of one IMU, and how to hand them to GTSAM."""

    name: str
    gyro_noise: float  #: rad/s/sqrt(Hz)
    gyro_bias_walk: float  #: rad/s^2/sqrt(Hz)
    accel_noise: float  #: m/s^2/sqrt(Hz)
    accel_bias_walk: float  #: m/s^3/sqrt(Hz)
    #: Error of integrating velocity into position (m/s/sqrt(Hz)); GTSAM's examples use 1e-4.
    integration_sigma: float = 1e-4
    #: What is left of the gyro bias in a rate the device has already corrected (CoreMotion's
    #: ``rotationRate``, which gravity-removed input comes with), rad/s: the prior on the bias
    #: about zero. A still start's mean gyro is no better: of a corrected rate it measures only
    #: the white noise's mean (1 s of the simulator's: ~3e-4 rad/s, 1 deg of yaw a minute).
    corrected_gyro_bias_sigma: float = 0.05
    #: Gyro white noise and bias walk for such a corrected rate (None: ``gyro_noise`` and
    #: ``gyro_bias_walk``): what is left of the bias moves as the device's estimate does,
    #: not as the part's own bias (``preintegration(gravity_removed=True)`` uses them).
    corrected_gyro_noise: float | None = None
    corrected_gyro_bias_walk: float | None = None
    #: That residual as a Gauss-Markov process of this correlation time (s) and stationary
    #: sigma ``corrected_gyro_bias_sigma`` (None: a plain walk): each keyframe's bias also
    #: gets a prior about zero (:func:`gauss_markov_node_sigma`), so that the walk cannot
    #: carry it further from zero than the process goes.
    corrected_gyro_tau: float | None = None

    def __post_init__(self) -> None:
        values = (
            self.gyro_noise,
            self.gyro_bias_walk,
            self.accel_noise,
            self.accel_bias_walk,
            self.integration_sigma,
            self.corrected_gyro_bias_sigma,
        )
        values += tuple(
            v
            for v in (
                self.corrected_gyro_noise,
                self.corrected_gyro_bias_walk,
                self.corrected_gyro_tau,
            )
            if v is not None
        )
        if not all(np.isfinite(v) and v > 0 for v in values):
            raise ValueError(f"IMU noise figures must be positive and finite, got {values}")

    def scaled(self, factor: float) -> ImuParams:
        """All figures times ``factor`` (to inflate a datasheet for unmodelled effects)."""
        return ImuParams(
            f"{self.name} x{factor:g}",
            self.gyro_noise * factor,
            self.gyro_bias_walk * factor,
            self.accel_noise * factor,
            self.accel_bias_walk * factor,
            self.integration_sigma,
            self.corrected_gyro_bias_sigma * factor,
            None if self.corrected_gyro_noise is None else self.corrected_gyro_noise * factor,
            None
            if self.corrected_gyro_bias_walk is None
            else self.corrected_gyro_bias_walk * factor,
            self.corrected_gyro_tau,
        )

    def gyro_figures(self, gravity_removed: bool = False) -> tuple[float, float]:
        """(white noise, bias walk) of the gyro input: the corrected rate's with
        ``gravity_removed`` (the app's input comes with CoreMotion's rotationRate)."""
        if not gravity_removed:
            return self.gyro_noise, self.gyro_bias_walk
        noise = self.gyro_noise if self.corrected_gyro_noise is None else self.corrected_gyro_noise
        walk = self.corrected_gyro_bias_walk
        return noise, self.gyro_bias_walk if walk is None else walk

    def gyro_bias_node_sigma(self, dt: float, gravity_removed: bool = False) -> float | None:
        """Per-axis sigma (rad/s) of a keyframe's gyro-bias prior about zero, ``dt`` after the
        previous keyframe; None when the gyro input's bias is a plain walk."""
        if not gravity_removed or self.corrected_gyro_tau is None:
            return None
        return gauss_markov_node_sigma(self.corrected_gyro_bias_sigma, self.corrected_gyro_tau, dt)

    def preintegration(self, gravity_removed: bool = False) -> gtsam.PreintegrationCombinedParams:
        """GTSAM's parameters, z-up world: real gravity for raw specific force, 0 without.

        With ``gravity_removed`` (the iLoco app's ``userAcceleration``) a sample is the
        kinematic acceleration itself, which is exactly the specific force of a world with
        no gravity, so a zero-gravity preintegration integrates it exactly.
        """
        g = 0.0 if gravity_removed else STANDARD_GRAVITY
        p = gtsam.PreintegrationCombinedParams.MakeSharedU(g)
        eye = np.eye(3)
        gyro_noise, gyro_walk = self.gyro_figures(gravity_removed)
        p.setGyroscopeCovariance(gyro_noise**2 * eye)
        p.setAccelerometerCovariance(self.accel_noise**2 * eye)
        p.setIntegrationCovariance(self.integration_sigma**2 * eye)
        p.setBiasOmegaCovariance(gyro_walk**2 * eye)
        p.setBiasAccCovariance(self.accel_bias_walk**2 * eye)
        return p


#: EuRoC's documented ADIS16448 (the VI-sensor's IMU), unchanged.
EUROC_ADIS16448 = ImuParams(
    "EuRoC ADIS16448",
    gyro_noise=1.6968e-4,
    gyro_bias_walk=1.9393e-5,
    accel_noise=2.0e-3,
    accel_bias_walk=3.0e-3,
)

#: EuRoC's ADIS16448 as it flies (V1_01's own samples and ground-truth biases; module docstring).
EUROC_IN_FLIGHT = ImuParams(
    "EuRoC ADIS16448 in flight (measured)",
    gyro_noise=3.0e-3,
    gyro_bias_walk=4.0e-5,
    accel_noise=8.0e-2,
    accel_bias_walk=1.5e-2,
)

#: The simulator's phone (:class:`iloco.sim.imu.ImuNoise`): twice EuRoC's, no inflation.
SIM_PHONE = ImuParams(
    "simulated phone (2x ADIS16448)",
    gyro_noise=3.4e-4,
    gyro_bias_walk=3.9e-5,
    accel_noise=4.0e-3,
    accel_bias_walk=6.0e-3,
    # The simulated CoreMotion removes the bias exactly (``rotation_rate = raw - bias``).
    corrected_gyro_bias_sigma=1e-5,
)

#: The same phone in a session whose CoreMotion keeps the residual measured on a real phone
#: (the simulator's ``gyro_residual``: a 5e-4 rad/s offset and a 1.2e-3 rad/s, 1 s
#: Gauss-Markov part per axis).
SIM_PHONE_RESIDUAL = replace(
    SIM_PHONE,
    name="simulated phone, CoreMotion residual",
    corrected_gyro_bias_sigma=1.3e-3,
    # Over a keyframe interval (<< 1 s) the Gauss-Markov part moves as a walk of
    # sigma * sqrt(2 / tau) = 1.7e-3 rad/s^2/sqrt(Hz) (room-loop 60 s, app stamps, before the
    # VO's anchor factors: fused ATE 1.16 cm with it; 2.41 cm with the part's own 3.9e-5;
    # 1.30 cm with 5e-3; 1.57 cm with it as white noise of 1.75e-3 rad/s/sqrt(Hz) instead.
    # With them, seeds 0-3: fused/VO 0.71x on average with it, 0.66x with 5e-3, 0.67x with
    # 1e-2, the worst seed 0.86x with each: the walk is not what is missing).
    corrected_gyro_bias_walk=1.7e-3,
    # The walk's missing half: a prior about zero at each keyframe. Seeds 0-4 (60 s, app
    # stamps): fused/VO 0.57x on average (1.26 / 0.80 / 0.80 / 0.87 / 1.06 cm against the VO's
    # 1.57 / 1.20 / 1.65 / 1.77 / 2.46), worst 0.80x; the walk alone 0.69x, worst 0.86x.
    corrected_gyro_tau=1.0,
)

#: A real iPhone: datasheet figures of its MEMS class, inflated (see the module docstring).
IPHONE = ImuParams(
    "iPhone (consumer MEMS, inflated)",
    gyro_noise=1.0e-3,
    gyro_bias_walk=1.0e-4,
    accel_noise=1.5e-2,
    accel_bias_walk=1.0e-2,
    # CoreMotion's bias estimate is good to about 0.1 deg/s once it has settled.
    corrected_gyro_bias_sigma=2e-3,
    # What is left of it moves as measured on a real phone (SIM_PHONE_RESIDUAL): these figures
    # on the simulator's room loop (60 s, app stamps, seeds 0-4), fused/VO with CoreMotion's
    # residual 0.61x on average against 0.76x with the part's walk (1e-4), and 0.58x against
    # 0.59x with the exact correction. No real recording of the app's stream has vision and a
    # reference to check them on.
    corrected_gyro_bias_walk=1.7e-3,
    corrected_gyro_tau=1.0,
)


def imu_name_for(name: str, metadata: dict) -> str:
    """Which IMU ``name`` means for this source: "auto" picks it from the source."""
    if name != "auto":
        return name
    source = str(metadata.get("source", "")).lower()
    return "sim" if source == "simulator" else "euroc" if source == "euroc" else "iphone"


def imu_params_for(name: str, metadata: dict) -> ImuParams:
    """The IMU noise figures: named, or ("auto") from the source.

    EuRoC's are those measured on its flying MAV, not the datasheet's (see
    :mod:`iloco.backend.imu_params`).
    """
    name = imu_name_for(name, metadata)
    if name == "sim" and metadata.get("coremotion_rate_residual"):
        return SIM_PHONE_RESIDUAL
    return {"sim": SIM_PHONE, "euroc": EUROC_IN_FLIGHT, "iphone": IPHONE}[name]
