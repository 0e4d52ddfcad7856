"""Our MAVLink outputs: a :class:`~companion.nav.navigator.Estimate` (SI, radians, geodetic) into ATTITUDE,
VISION_POSITION_ESTIMATE, VISION_SPEED_ESTIMATE and ODOMETRY, and our HEARTBEAT, TIMESYNC answer, origin and
stream requests. The one place the outputs' units are converted (ms, µs, degE7, mm, NED about the origin)."""

from __future__ import annotations

from companion.adapters.mavlink_dialect import mavlink
from companion.nav import earth
from companion.nav.rotation import dcm_to_quat

IMU_MSG_IDS = {
    "RAW_IMU": mavlink.MAVLINK_MSG_ID_RAW_IMU,
    "SCALED_IMU": mavlink.MAVLINK_MSG_ID_SCALED_IMU,
    "SCALED_IMU2": mavlink.MAVLINK_MSG_ID_SCALED_IMU2,
    "SCALED_IMU3": mavlink.MAVLINK_MSG_ID_SCALED_IMU3,
    "HIGHRES_IMU": mavlink.MAVLINK_MSG_ID_HIGHRES_IMU,
}


class MavlinkOut:
    """Builds our messages with the current link's encoder (``mav_of()``: a reopened link brings a new one); it
    sends nothing itself."""

    def __init__(self, mav_of) -> None:
        self._mav_of = mav_of

    @property
    def mav(self):
        return self._mav_of()

    def attitude(self, t: float, att) -> object:
        """ATTITUDE at sensor time ``t`` [s] from ``Navigator.attitude()``: ((roll, pitch, yaw), body rates)."""
        (r, p, y), w = att
        return self.mav.attitude_encode(round(t * 1e3) & 0xFFFFFFFF, r, p, y, w[0], w[1], w[2])

    def estimate(self, t: float, est, origin: tuple[float, float, float], reset_counter: int, odometry: bool):
        """(NED position about ``origin`` (lat rad, lon rad, alt m), [VISION_POSITION_ESTIMATE,
        VISION_SPEED_ESTIMATE, ODOMETRY if ``odometry``]) at sensor time ``t``."""
        ned = earth.geodetic_to_ned(est.lat_rad, est.lon_rad, est.alt_m, *origin)
        r, p, y = est.euler_rad.tolist()
        sp, se = est.sd_pos_n_m**2, est.sd_euler_rad**2
        cov = [0.0] * 21
        cov[0], cov[6], cov[11], cov[15], cov[18], cov[20] = (*sp.tolist(), *se.tolist())
        usec = round(t * 1e6)
        rc = reset_counter & 0xFF
        mav = self.mav
        msgs = [mav.vision_position_estimate_encode(usec, *ned.tolist(), r, p, y, cov, rc)]
        sv = (est.sd_vel_n_mps**2).tolist()
        vcov = [sv[0], 0.0, 0.0, 0.0, sv[1], 0.0, 0.0, 0.0, sv[2]]
        msgs.append(mav.vision_speed_estimate_encode(usec, *est.vel_n_mps.tolist(), vcov, rc))
        if odometry:
            msgs.append(self.odometry(est, ned, usec, rc))
        return ned, msgs

    def odometry(self, est, ned, usec: int, rc: int):
        # ArduPilot accepts only frame LOCAL_FRD with child BODY_FRD; PX4 wants estimator_type VIO, never GPS_INS.
        q = dcm_to_quat(est.C_b_n).tolist()
        v_b = (est.C_b_n.T @ est.vel_n_mps).tolist()
        w = est.omega_b_rps.tolist()
        nan21 = [float("nan")] * 21
        return self.mav.odometry_encode(
            usec,
            mavlink.MAV_FRAME_LOCAL_FRD,
            mavlink.MAV_FRAME_BODY_FRD,
            *ned.tolist(),
            q,
            *v_b,
            *w,
            nan21,
            nan21,
            rc,
            mavlink.MAV_ESTIMATOR_TYPE_VIO,
            0,
        )

    def heartbeat(self, active: bool, custom_mode: int = 0, booting: bool = False):
        """Our HEARTBEAT: ACTIVE or STANDBY; BOOT (``booting``) while the navigation core loads, so that nobody
        takes the link's early HEARTBEAT for a companion that listens; ``custom_mode`` carries the heading's state
        (see the service)."""
        if booting:
            status = mavlink.MAV_STATE_BOOT
        else:
            status = mavlink.MAV_STATE_ACTIVE if active else mavlink.MAV_STATE_STANDBY
        return self.mav.heartbeat_encode(
            mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, custom_mode, status
        )

    def timesync(self, tc1_ns: int, ts1: int):
        return self.mav.timesync_encode(tc1_ns, ts1)

    def set_origin(self, target: int, lat_deg: float, lon_deg: float, alt_m: float, t: float):
        """SET_GPS_GLOBAL_ORIGIN (degE7, mm) at sensor time ``t``."""
        return self.mav.set_gps_global_origin_encode(
            target, round(lat_deg * 1e7), round(lon_deg * 1e7), round(alt_m * 1e3), round(t * 1e6)
        )

    def stream_requests(self, target: int, imu_message: str, imu_hz: float, gps_hz: float, origin: bool) -> list:
        """SET_MESSAGE_INTERVAL for our IMU message and GPS_RAW_INT, and (``origin``) a GPS_GLOBAL_ORIGIN request."""
        mav = self.mav
        interval = mavlink.MAV_CMD_SET_MESSAGE_INTERVAL
        msgs = [
            mav.command_long_encode(target, 1, interval, 0, msg_id, 1e6 / rate, 0, 0, 0, 0, 0)
            for msg_id, rate in ((IMU_MSG_IDS[imu_message], imu_hz), (mavlink.MAVLINK_MSG_ID_GPS_RAW_INT, gps_hz))
        ]
        if origin:
            req, origin_id = mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN
            msgs.append(mav.command_long_encode(target, 1, req, 0, origin_id, 0, 0, 0, 0, 0, 0))
        return msgs
