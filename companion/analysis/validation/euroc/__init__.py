"""`companion validate euroc`: vision-aided INS on the real IMU of EuRoC MAV "Vicon Room 1 01".

The IMU is the real ADIS16448 stream (200 Hz, as recorded: its gyro z bias of about 0.077 rad/s included);
the GPS and the feature tracks are synthesized from the Vicon truth, seeded, as documented here. Our filter runs
with and without vision, pyins runs as a peer on the same GPS, and everything is scored against the truth.

Frames and origin
    World: Vicon, gravity-aligned, z up. It is mapped to local NED by :func:`companion.analysis.data.euroc.world_to_ned`
    (north = world y, east = world x, down = −world z; the world's yaw origin is arbitrary, so this is a choice)
    with the world origin placed at the geodetic origin :data:`ORIGIN_LAT_DEG`, :data:`ORIGIN_LON_DEG`,
    :data:`ORIGIN_ALT_M` (47.3764° N, 8.5481° E, 450 m ellipsoidal: Zurich, where the data was recorded; at
    room scale any origin gives the same numbers up to the Earth rate, whose direction the arbitrary yaw
    origin makes wrong by at most 1.5e-4 rad/s, a thousandth of the gyro bias the filter estimates).
    Body: ``body.yaml`` gives no body extrinsics and ``imu0_sensor.yaml``'s T_BS is the identity, so the body
    is the IMU frame S. S has x up, y right and z along the camera's optical axis; our filter wants FRD, so
    the body frame b is S relabelled: b_x = S_z, b_y = S_y, b_z = −S_x (:data:`C_S_B`, a fixed rotation, no
    physical change). On the ground b is pitched about 22° nose down (the camera looks down).
    Camera: ``cam0_sensor.yaml``'s T_BS maps cam0 vectors and points into S (camera-to-IMU), so
    C_b_c = (C_S_B · R_BS)ᵀ and the camera's lever arm is C_S_B · t_BS (6.8 cm, mostly to the left).

Synthesized GPS (:func:`synthesize_gps`)
    1 Hz at truth epochs t = 0, 1, 2, … s; antenna at the IMU (no lever arm). Position: truth + N(0, 0.5 m)
    on north, east and down. Velocity: GpsFix requires a horizontal velocity (ArduPilot and PX4 receivers
    report one), so it is the truth velocity + N(0, :data:`GPS_SIGMA_VEL_MPS` = 0.05 m/s) on each NED axis
    (a u-blox M8/M9-class speed accuracy), with vertical velocity; accuracies are reported as 0.5 m and
    0.05 m/s. The noise of every fix of the recording is drawn fix by fix, so a shortened window sees the same
    first fixes. pyins gets the same fixes, position only (a position-aided peer) and, as a second
    peer row, position and velocity.

Synthesized feature tracks (:func:`room_landmarks`, :func:`synthesize_tracks`)
    Landmarks uniformly at random (seeded, 5 per m²) on the four walls (0–3.5 m high) and the floor of a box
    x ∈ [−4, 4] m, y ∈ [−4, 5] m (world): the truth stays within x ∈ [−2.2, 2.2], y ∈ [−2.5, 3.4],
    z ∈ [0.9, 1.9], so walls are 1.5–2 m beyond the flown extent (Vicon Room 1 is about 8 m across). The box is
    convex, so no landmark hides another. At every truth epoch (20 Hz, the camera rate) each landmark is taken
    into cam0 with the truth pose and the extrinsics (:func:`sitl.sensors.camera_points`, the simulator's own
    transform), projected with cam0's pinhole intrinsics and radial-tangential distortion
    (``cv2.projectPoints``), kept if in front (z > 0.2 m) and inside the 752×480 image, perturbed by 2 px
    (1σ, independent per axis) in the distorted image, and undistorted to normalized coordinates with the
    camera worker's own :meth:`companion.camera.model.CameraModel.undistort`. Track id = landmark index.
    σ on the normalized plane is published as 2 px / f_x, as the camera worker does (the undistortion
    stretches the noise by 1.25× at the median track and up to 1.5× at the corners; see ``sigma_scale`` below).

Filter configuration (:func:`validation_config`)
    FilterConfig's defaults are the paper's airframe: gyro bias σ 1 mrad/s and accelerometer bias σ 1 mg. The
    real gyro z bias (0.077 rad/s) is 77σ of that and the accelerometer biases (up to 0.15 m/s² in the
    dataset's reference) 15σ, so this dataset uses its own configuration:
    - bias priors :data:`GYRO_BIAS_SIGMA_RPS` = 0.05 rad/s and :data:`ACCEL_BIAS_SIGMA_MPS2` = 0.2 m/s²;
    - the IMU noise densities of ``imu0_sensor.yaml`` ×:data:`IMU_NOISE_INFLATION` = 3 and the bias walks
      ×:data:`BIAS_RW_INFLATION` = 3: in flight, 50 ms increments of this IMU differ from the Vicon truth by
      2.0–2.8× the datasheet accelerometer density and 2× the gyro density (the hexacopter's vibration);
    - GPS σ as synthesized;
    - vision with cam0's extrinsics (C_b_c, lever arm), room-scale baselines (a keyframe pair is fused 1 s
      apart and refused below :data:`VISION_MIN_BASELINE_M` = 0.15 m) and ``sigma_scale`` =
      :data:`VISION_SIGMA_SCALE` = 2: with the truth poses, the 5-DOF measurement's NIS on these tracks
      averages 11.8 at the published σ (5 expected: the undistortion stretch, and the errors-in-variables bias
      of the 2-point start at room depths) and 4.5 at 2σ. The joint 5-DOF solve (``estimate_rotation``, the
      default) is kept: its rotation part calibrates the 0.077 rad/s gyro bias within seconds.
    - the sliding window (``mode = "window"``) refuses a pair whose direction's 1σ exceeds
      :data:`VISION_WINDOW_MAX_DIRECTION_SD_DEG` = 5°: past a few degrees the first-order covariance no longer
      describes the error (the NIS at the truth poses has heavy tails), and the window, pairing every other
      frame, would fuse ten times the pair's count of them. The single pair keeps every pair (refusing them there
      loses the few it has: median 2.08° instead of 1.46° on seeds 0–4).

Initial state (:func:`initial_state`), the same for every filter
    At t = 0 (the vehicle stands still): position from the first GPS fix (σ 0.5 m), velocity zero (σ 0.1 m/s),
    roll and pitch levelled on the mean specific force of the first 0.5 s (σ 1°), heading = truth heading +
    :data:`INITIAL_YAW_ERROR_DEG` (σ 0.2 rad), biases zero. Monte Carlo runs (``--runs``) draw the heading
    error from its σ instead, and use new GPS, landmarks and pixel noise.

Consistency
    Heading NEES (err/σ)² per epoch (1 DOF); over M Monte Carlo runs its average at each epoch, the ANEES, has
    the 95% bounds χ²_M(0.025, 0.975)/M, and the figure reported is the time average over t ≥ 20 s with the
    fraction of epochs inside the bounds. A single run reports its mean NEES over t ≥ 20 s and the fraction of
    epochs below χ²_1(0.95) = 3.84 (95% expected).
"""

from __future__ import annotations

from .cli import add_arguments, generators, main, print_table, run_args, run_validation
from .data import (
    ACCEL_BIAS_SIGMA_MPS2,
    BIAS_RW_INFLATION,
    C_S_B,
    CHI2_1_95,
    DATASET,
    GPS_RATE_HZ,
    GPS_SIGMA_POS_M,
    GPS_SIGMA_VEL_MPS,
    GYRO_BIAS_SIGMA_RPS,
    HEADING_RMS_BAR_DEG,
    IMU_NOISE_INFLATION,
    INITIAL_LEVEL_SIGMA_RAD,
    INITIAL_YAW_ERROR_DEG,
    INITIAL_YAW_SIGMA_RAD,
    LANDMARK_DENSITY_PER_M2,
    LEVEL_WINDOW_S,
    MIN_DEPTH_M,
    ORIGIN_ALT_M,
    ORIGIN_LAT_DEG,
    ORIGIN_LON_DEG,
    PIXEL_SIGMA_PX,
    ROOM_WALL_HEIGHT_M,
    ROOM_X_M,
    ROOM_Y_M,
    SCORE_AFTER_S,
    VISION_INTERVAL_S,
    VISION_MIN_BASELINE_M,
    VISION_SIGMA_SCALE,
    VISION_WINDOW_MAX_DIRECTION_SD_DEG,
    Array,
    Cam0,
    Sequence,
    imu_samples,
    load_cam0,
    load_sequence,
)
from .frames import real_track_frames, run_real_frames
from .peer import run_pyins
from .plots import plot_nees, plot_run
from .run import RunResult, initial_state, run_navigator, validation_config
from .scoring import monte_carlo_anees, summarize
from .synthesis import (
    SyntheticTracks,
    landmarks_ecef,
    project_cam0,
    room_landmarks,
    sim_camera,
    synthesize_gps,
    synthesize_tracks,
    truth_samples,
)

__all__ = [
    "ACCEL_BIAS_SIGMA_MPS2",
    "BIAS_RW_INFLATION",
    "CHI2_1_95",
    "C_S_B",
    "DATASET",
    "GPS_RATE_HZ",
    "GPS_SIGMA_POS_M",
    "GPS_SIGMA_VEL_MPS",
    "GYRO_BIAS_SIGMA_RPS",
    "HEADING_RMS_BAR_DEG",
    "IMU_NOISE_INFLATION",
    "INITIAL_LEVEL_SIGMA_RAD",
    "INITIAL_YAW_ERROR_DEG",
    "INITIAL_YAW_SIGMA_RAD",
    "LANDMARK_DENSITY_PER_M2",
    "LEVEL_WINDOW_S",
    "MIN_DEPTH_M",
    "ORIGIN_ALT_M",
    "ORIGIN_LAT_DEG",
    "ORIGIN_LON_DEG",
    "PIXEL_SIGMA_PX",
    "ROOM_WALL_HEIGHT_M",
    "ROOM_X_M",
    "ROOM_Y_M",
    "SCORE_AFTER_S",
    "VISION_INTERVAL_S",
    "VISION_MIN_BASELINE_M",
    "VISION_SIGMA_SCALE",
    "VISION_WINDOW_MAX_DIRECTION_SD_DEG",
    "Array",
    "Cam0",
    "RunResult",
    "Sequence",
    "SyntheticTracks",
    "add_arguments",
    "generators",
    "imu_samples",
    "initial_state",
    "landmarks_ecef",
    "load_cam0",
    "load_sequence",
    "main",
    "monte_carlo_anees",
    "plot_nees",
    "plot_run",
    "print_table",
    "project_cam0",
    "real_track_frames",
    "room_landmarks",
    "run_args",
    "run_navigator",
    "run_pyins",
    "run_real_frames",
    "run_validation",
    "sim_camera",
    "summarize",
    "synthesize_gps",
    "synthesize_tracks",
    "truth_samples",
    "validation_config",
]
