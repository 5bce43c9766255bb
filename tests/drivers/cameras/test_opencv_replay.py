"""OpenCV adapter on real files through cv2.VideoCapture, and the replay camera."""

from __future__ import annotations

import os
import threading

import cv2
import numpy as np
import pytest

from algorithms.stack import ImageStack, save_stack
from algorithms.lights import DistantLights
from drivers.cameras.opencv import EndOfStream, OpenCVCamera
from drivers.cameras.replay import ReplayCamera
from drivers.errors import DeviceNotFound, DeviceTimeout, NotSupported

pytestmark = pytest.mark.timeout(120)


def _levels(n):
    return [int(20 + 40 * i) for i in range(n)]


@pytest.fixture
def video(tmp_path):
    path = tmp_path / "seq.avi"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (64, 48), True)
    assert w.isOpened()
    for v in _levels(5):
        w.write(np.full((48, 64, 3), v, np.uint8))
    w.release()
    return path


def test_video_file_frames_roi_flush_and_end_of_stream(video):
    cam = OpenCVCamera(str(video), roi=(8, 4, 32, 16), flush_frames=1)
    cam.open()
    try:
        info = cam.info()
        assert info.identity["sensor"] == [64, 48] and info.shape == (16, 32)
        f = cam.grab(5)
        assert f.shape == (16, 32) and f.bits == 8 and f.index == 1
        assert abs(f.data.mean() * 255 - 20) < 3
        cam.cue(1)  # a light change: the next frame (stale) is flushed
        f = cam.grab(5)
        assert f.meta["flushed"] == 1 and abs(f.data.mean() * 255 - 100) < 3 and f.index == 3
        cam.cue(1)  # same light: no flush
        assert abs(cam.grab(5).data.mean() * 255 - 140) < 3
        cam.grab(5)
        with pytest.raises(EndOfStream, match="end of stream after 5"):
            cam.grab(5)
    finally:
        cam.close()


def test_image_sequence_pattern(tmp_path):
    for i, v in enumerate(_levels(3)):
        cv2.imwrite(str(tmp_path / f"f{i:02d}.png"), np.full((20, 30), v, np.uint8))
    cam = OpenCVCamera(str(tmp_path / "f%02d.png"), flush_frames=0)
    cam.open()
    got = [round(cam.grab(5).data.mean() * 255) for _ in range(3)]
    assert got == _levels(3)
    with pytest.raises(EndOfStream):
        cam.grab(5)
    cam.close()


def test_missing_source_is_device_not_found(tmp_path):
    with pytest.raises(DeviceNotFound):
        OpenCVCamera(str(tmp_path / "none.avi")).open()


def test_stalled_stream_times_out_then_recovers(tmp_path):
    """A FIFO fed MJPEG by a 'camera' that stalls: grab times out, and works again when data flows."""
    fifo = tmp_path / "cam.mjpg"
    os.mkfifo(fifo)
    rng = np.random.default_rng(0)
    jpegs = [cv2.imencode(".jpg", rng.integers(0, 255, (64, 64), dtype=np.uint8))[1].tobytes() for _ in range(8)]
    resume, done = threading.Event(), threading.Event()

    def camera():
        fd = os.open(fifo, os.O_WRONLY)
        try:
            sent = 0
            while sent < 2_000_000:  # enough for FFmpeg's probe
                for j in jpegs:
                    sent += os.write(fd, j)
            resume.wait(60)
            for _ in range(20):
                for j in jpegs:
                    os.write(fd, j)
        except BrokenPipeError:
            pass
        finally:
            os.close(fd)
            done.set()

    threading.Thread(target=camera, daemon=True).start()
    cam = OpenCVCamera(str(fifo), flush_frames=0, backend=cv2.CAP_FFMPEG)
    cam.open()
    try:
        n = 0
        with pytest.raises(DeviceTimeout, match="no answer within 0.3 s"):
            while n < 100_000:
                cam.grab(0.3)
                n += 1
        assert n > 10
        resume.set()
        f = cam.grab(10)  # drains the late read, then a fresh frame
        assert f.shape == (64, 64)
    finally:
        resume.set()
        cam.close()
    done.wait(10)


def test_replay_serves_frames_by_cue(tmp_path):
    frames = np.stack([np.full((12, 16), v / 255, np.float32) for v in _levels(4)])
    save_stack(ImageStack(frames, DistantLights(np.eye(3)[[0, 1, 2, 2]] + [0, 0, 1])), tmp_path, bits=16)
    cam = ReplayCamera(tmp_path, roi=(0, 0, 8, 6))
    cam.open()
    assert cam.k == 4
    assert [round(cam.grab(1).data.mean() * 255) for _ in range(5)] == _levels(4) + _levels(1)
    cam.cue(2)
    f = cam.grab(1)
    assert f.shape == (6, 8) and f.meta["source"] == "02.png" and f.bits == 16
    cam.cue("dark")
    with pytest.raises(NotSupported, match="no dark frame"):
        cam.grab(1)
    with pytest.raises(DeviceNotFound):
        ReplayCamera(tmp_path / "nope").open()


def test_configure_checks_values_before_storing_them(tmp_path):
    frames = np.stack([np.full((12, 16), v / 255, np.float32) for v in _levels(3)])
    save_stack(ImageStack(frames, DistantLights(np.eye(3) + [0, 0, 1])), tmp_path, bits=16)
    for cam in (ReplayCamera(tmp_path), OpenCVCamera(str(tmp_path / "%02d.png"), flush_frames=0)):
        cam.open()
        try:
            for bad in ({"exposure_ms": 0}, {"exposure_ms": float("nan")}, {"gain": -1.0},
                        {"roi": (0, 0, 0, 4)}, {"roi": (-1, 0, 4, 4)}, {"roi": (0, 0, 4)}):
                with pytest.raises(ValueError):
                    cam.configure(**bad)
            cam.configure(exposure_ms=12.5, roi=(2, 1, 8, 6))
            f = cam.grab(5)
            assert f.shape == (6, 8) and f.exposure_ms == 12.5 and cam.info().shape == (6, 8)
        finally:
            cam.close()
