"""Pure navigation core: strapdown INS, error-state Kalman filter, GPS and vision measurements.

Nothing in this package reads a clock, a socket or a file, or logs: it takes timestamped samples in the
types of :mod:`companion.nav.types` and returns estimates and status records.

Conventions (docs/design.md §2), stated here once and used everywhere
-----------------------------------------------------------------
Frames
    ``e``  ECEF, WGS-84.
    ``n``  local-level NED at the current position (x north, y east, z down).
    ``b``  body FRD (x forward, y right, z down).
    ``c``  camera, OpenCV convention (x right, y down, z along the optical axis). A nose camera looking along
           the roll axis has ``c_x = b_y``, ``c_y = b_z``, ``c_z = b_x`` (:data:`companion.nav.rotation.C_B_C_NOSE`).
Rotations
    ``C_b_n`` is the direction cosine matrix that maps body vectors into n: ``v_n = C_b_n @ v_b`` (the paper's
    C_b^n); ``C_n_b = C_b_n.T``. Quaternions are Hamilton, scalar first ``[w, x, y, z]`` (as MAVLink sends them);
    ``q_b_n`` is the same rotation as ``C_b_n``. Euler angles are ZYX yaw-pitch-roll:
    ``C_b_n = Rz(yaw) @ Ry(pitch) @ Rx(roll)``.
Units
    SI inside: metres, seconds, radians, m/s, rad/s. Names carry frame and unit where they could be misread
    (``vel_n_mps``, ``omega_ib_b_rps``, ``lat_rad``). Unit conversion happens in the adapters only.
Time
    float seconds on the autopilot's clock for every sample. The core never reads a clock.
Error state (the filter's own error definition, estimate minus truth, as in the paper's eq. 11 and 18)
    ``dr_n``   position error in metres, NED at the true position: estimate minus truth.
    ``dv_n``   velocity error, ``vel_hat − vel``.
    ``phi``    attitude error (the paper's platform misalignment, eq. 18): ``C_b_n_hat = exp(−[phi×]) C_b_n``.
    ``dbg``    gyro bias error ``b_g_hat − b_g``; ``dba`` accelerometer bias error ``b_a_hat − b_a``.
    Closed-loop correction subtracts the estimated error (:func:`companion.nav.state.correct`).
"""
