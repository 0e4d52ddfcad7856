"""GPS/INS on a real car drive (the ``rtk_drive`` dataset): our Navigator and pyins on the same inputs.

The drive (549 s, MEMS IMU at 100 Hz, RTK GNSS at 4 Hz, described in ``companion.analysis.data.fetch``) is turned into
the inputs of a drone-class GPS/INS and both filters are run on them in the same process:

* **IMU**: rotated from the sensor axes into the vehicle body frame (FRD) with the documented mounting, its time
  stamps moved by the documented offset, and put on the clock of the RTK solution (GPST, seconds from its first
  epoch). Both filters get the same rate samples; ours as trapezoidal increments over each sample interval, pyins
  computes the same from the rate samples itself (``compute_increments_from_imu(..., "rate")``).
* **GPS**: the 4 Hz RTK fixes decimated to 1 Hz and degraded with seeded white noise (σ 1.5 m north and east, 3 m
  down, 0.1 m/s per velocity axis; ``numpy.random.Generator``, no global state); simulated 15 s outages every
  60 s withhold the fixes. The receiver reports these σ as its accuracy; both filters fuse position and velocity at
  the antenna with the same lever arm.
* **Reference**: every fixed (Q = 1) RTK epoch, including the withheld ones.

Conventions (the data README and the data author's ``drive_config.py``/``GNSS_IMU.py`` in rtklibexplorer/GNSS_IMU):

* Mounting: the author adds the two roll/pitch/yaw triples, (180, 0, 180) + (0, −6.79, 5.35) = (180, −6.79,
  185.35) deg, and forms Groves' coordinate transformation matrix from them, ``f_b = C f_imu`` with
  ``C = euler_to_dcm(180°, −6.79°, 185.35°).T`` in our ZYX convention. This is what levels the parked car (pitch
  0.0°, roll −1.1° on the first 34 s); composing the two rotations instead leaves a 13° pitch.
* Lever arms: offsets from the vehicle origin in the body frame (forward, right, down): IMU (0, 0, −0.65) m, antenna
  (0, −0.05, −0.65) m, so the antenna sits at (0, −0.05, 0) m from the IMU, our navigation point. (The author's
  code uses imu − antenna; with 5 cm either sign is far below what 1.5 m fixes can resolve.)
* IMU time: the stamps lag by 0.125 s, so ``t_true = stamp + imu_time_offset_s`` with ``imu_time_offset_s =
  −0.125`` (the author's ``imu_t_off``). Checked: fed RTK-grade fixes (4 Hz, 2 cm) our filter's residuals are
  smallest at −0.125 s of the offsets −0.25 … +0.125 s in steps of 1/16 s (2.0 cm against 2.2–2.8 cm).
* RTK velocity: the ``.pos`` file's velocity is north, east, **up** (the loader returns NED). It is the mean over
  the preceding 0.25 s epoch interval, i.e. valid 0.125 s *before* its stamp (checked against the position
  differences: :func:`rtk_velocity_lag_s`); it is re-timed to the epoch as the mean of two consecutive values
  before it is degraded or compared.

Outputs: ``metrics.json``, PNG plots and a side-by-side table (:func:`main`, ``companion validate rtk``).
"""

from __future__ import annotations

from .cli import TABLE_ROWS, ValidationResult, format_table, main, validate
from .inputs import (
    DATASET,
    DEFAULT_CONFIG,
    HEADING_MAX_YAW_RATE_RPS,
    HEADING_MIN_SPEED_MPS,
    PROJECT_ROOT,
    RTK_EPOCH_S,
    RTK_VELOCITY_LAG_S,
    SETTLE_S,
    Array,
    DriveGeometry,
    DriveInputs,
    GpsDegradation,
    Outage,
    Reference,
    build_inputs,
    imu_samples,
    load_filter_config,
    ned_from,
    retimed_rtk_velocity,
    rtk_velocity_lag_s,
    single_threaded_blas,
)
from .peer import pyins_sensor_models, run_pyins
from .plots import write_plots
from .run import InitialState, Track, run_ours
from .scoring import Errors, data_checks, evaluate, track_errors

__all__ = [
    "DATASET",
    "DEFAULT_CONFIG",
    "HEADING_MAX_YAW_RATE_RPS",
    "HEADING_MIN_SPEED_MPS",
    "PROJECT_ROOT",
    "RTK_EPOCH_S",
    "RTK_VELOCITY_LAG_S",
    "SETTLE_S",
    "TABLE_ROWS",
    "Array",
    "DriveGeometry",
    "DriveInputs",
    "Errors",
    "GpsDegradation",
    "InitialState",
    "Outage",
    "Reference",
    "Track",
    "ValidationResult",
    "build_inputs",
    "data_checks",
    "evaluate",
    "format_table",
    "imu_samples",
    "load_filter_config",
    "main",
    "ned_from",
    "pyins_sensor_models",
    "retimed_rtk_velocity",
    "rtk_velocity_lag_s",
    "run_ours",
    "run_pyins",
    "single_threaded_blas",
    "track_errors",
    "validate",
    "write_plots",
]
