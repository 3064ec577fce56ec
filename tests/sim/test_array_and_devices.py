"""The simulated array's ground truth and the sim devices' behaviour, faults included."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from rig.config import RigConfig
from rig.errors import CameraDisconnected, FrameDropped, TurntableAlarm
from rig.types import CameraId, Frame
from sim.array import build_array
from sim.rig import build_sim_rig
from sim.scene import Scene


def test_default_array_is_6x8_planar_looking_at_the_table() -> None:
    config = RigConfig()
    array = build_array(config)
    assert len(array.cameras) == 48
    centers = np.array([t.camera.center_rig for t in array.cameras.values()])
    assert np.abs(centers[:, 2]).max() < 0.01  # planar (mounting jitter of a few mm)
    assert np.ptp(centers[:, 0]) == pytest.approx(7 * 0.06, abs=0.01)
    assert np.ptp(centers[:, 1]) == pytest.approx(5 * 0.06, abs=0.01)
    r0c0 = array.cameras[CameraId(0, 0)].camera.center_rig
    r5c7 = array.cameras[CameraId(5, 7)].camera.center_rig
    assert r0c0[0] < r5c7[0] and r0c0[1] < r5c7[1]  # row 0 at the top (rig y down), column 0 at the left
    table_origin_rig = array.T_rig_table(0.0).t
    for truth in array.cameras.values():
        pixel, z = truth.camera.project(table_origin_rig[None])
        # converging cameras: the axis point is straight ahead, at the camera's distance from it
        assert z[0] == pytest.approx(np.linalg.norm(truth.camera.center_rig - table_origin_rig), abs=0.005)
        # aimed at the axis, within 4 sigma of the mounting error (rotation, principal point, position)
        fx = truth.camera.K[0, 0]
        sim = config.sim
        sigma_px = np.hypot(fx * np.radians(sim.rotation_jitter_deg), sim.principal_point_jitter_px)
        sigma_px = np.hypot(sigma_px, fx * sim.position_jitter_m)
        assert np.abs(pixel[0] - np.array([319.5, 239.5])).max() < 4 * sigma_px
    # a head (0.16 m wide) at 1 m fills a good part of the 640 px width
    fx = array.cameras[CameraId(2, 3)].camera.K[0, 0]
    assert 150 < 0.16 * fx < 400


def test_each_camera_differs_and_the_array_is_deterministic_per_seed() -> None:
    a, b = build_array(RigConfig()), build_array(RigConfig())
    c = build_array(RigConfig().with_updates(sim={"seed": 1}))
    ks = np.array([t.camera.K[0, 0] for t in a.cameras.values()])
    assert len(np.unique(np.round(ks, 6))) == 48 and np.std(ks) / np.mean(ks) > 0.002
    for view in a.cameras:
        np.testing.assert_array_equal(a.cameras[view].camera.K, b.cameras[view].camera.K)
        np.testing.assert_array_equal(a.cameras[view].camera.dist, b.cameras[view].camera.dist)
        np.testing.assert_array_equal(a.cameras[view].color_gain, b.cameras[view].color_gain)
    assert not np.allclose(a.cameras[CameraId(0, 0)].camera.K, c.cameras[CameraId(0, 0)].camera.K)


def test_turntable_json_and_pose() -> None:
    array = build_array(RigConfig())
    turntable = array.turntable_json()
    np.testing.assert_allclose(turntable["axis_rig"], [0, -1, 0])  # table axis points up = rig -y
    T = array.T_rig_table(90.0)
    np.testing.assert_allclose(T.apply(np.array([0.1, 0, 0])), T.t + np.array([0, 0, 0.1]), atol=1e-12)


def test_camera_trigger_read_and_timestamps(config) -> None:
    config = config.with_updates(sim={"timing": {"jitter_us": 300.0}})
    with build_sim_rig(config, "sphere") as devices:
        statuses = [camera.trigger() for camera in devices.cameras.values()]
        frames = [status.wait(10) for status in statuses]
        assert all(f.image.shape == (120, 160, 3) and f.image.dtype == np.uint8 for f in frames)
        assert all(f.truth["mask"].any() for f in frames)
        stamps = np.array([f.timestamp_ns for f in frames])
        # one hardware-like trigger pulse: the spread is the exposure jitter (300 us sigma), not the call order
        assert 0 < np.ptp(stamps) < 8 * 300e3
        camera = next(iter(devices.cameras.values()))
        assert camera.read() is frames[0]
        second = camera.trigger().wait(10)
        assert second.sequence == frames[0].sequence + 1


def test_sensor_noise_is_deterministic_per_scene_and_differs_between_scenes(config) -> None:
    """A background plate and a subject's capture must not share one noise pattern (no two real exposures do),
    while the same scene and seed repeat exactly."""

    def first_frame(scene: str) -> Frame:
        with build_sim_rig(config, scene) as devices:
            return devices.cameras[CameraId(0, 0)].trigger().wait(10)

    empty, again, sphere = first_frame("empty"), first_frame("empty"), first_frame("sphere")
    np.testing.assert_array_equal(empty.image, again.image)
    backdrop = ~cv2.dilate(sphere.truth["mask"].astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    difference = empty.image[backdrop].astype(float) - sphere.image[backdrop].astype(float)
    # Two independent exposures of the backdrop (~180 grey levels): each has read noise 1.5 and shot noise
    # 2 * sqrt(180 / 255) = 1.68 grey levels, so the difference sqrt(2) * 2.25 = 3.18 (measured 3.20), not zero.
    assert 3.18 * 0.95 < difference.std() < 3.18 * 1.05


def test_disconnect_fault_after_n_frames(config) -> None:
    config = config.with_updates(sim={"faults": {"disconnect": ["r1c2"], "disconnect_after": 1}})
    with build_sim_rig(config, Scene("empty", ())) as devices:
        camera = devices.cameras[CameraId(1, 2)]
        camera.trigger().wait(10)
        with pytest.raises(CameraDisconnected, match="r1c2"):
            camera.trigger().wait(10)
        assert camera.read_configuration()["state"] == "disconnected"
        devices.cameras[CameraId(0, 0)].trigger().wait(10)  # the others keep working


def test_drop_rate_drops_some_frames_deterministically(config) -> None:
    config = config.with_updates(sim={"timing": {"drop_rate": 0.3}})
    outcomes = []
    for _ in range(2):
        with build_sim_rig(config, Scene("empty", ())) as devices:
            camera = devices.cameras[CameraId(0, 0)]
            run = []
            for _ in range(30):
                try:
                    camera.trigger().wait(10)
                    run.append(True)
                except FrameDropped:
                    run.append(False)
            outcomes.append(run)
    assert outcomes[0] == outcomes[1]
    assert 3 <= outcomes[0].count(False) <= 18


def test_turntable_homing_alarm_and_moves(config) -> None:
    config = config.with_updates(sim={"faults": {"turntable_alarm_deg": 45.0}})
    with build_sim_rig(config, Scene("empty", ())) as devices:
        table = devices.turntable
        with pytest.raises(TurntableAlarm, match="not homed"):
            table.set(10).wait(1)
        table.home().wait(1)
        table.set(30).wait(1)
        assert table.locate() == 30
        with pytest.raises(TurntableAlarm, match="45"):
            table.set(60).wait(1)
        assert table.status()["state"] == "alarm"
        with pytest.raises(TurntableAlarm, match="alarm"):
            table.set(0).wait(1)
        table.home().wait(1)
        table.set(10).wait(1)


def test_timed_turntable_move_can_be_stopped(config) -> None:
    config = config.with_updates(sim={"timing": {"degrees_per_s": 100.0}})
    with build_sim_rig(config, Scene("empty", ())) as devices:
        table = devices.turntable
        table.home().wait(1)
        table.set(20).wait(2)
        assert table.locate() == pytest.approx(20)
        status = table.set(300)
        table.stop()
        with pytest.raises(Exception, match="stopped"):
            status.wait(2)
        assert 20 <= table.locate() < 300
