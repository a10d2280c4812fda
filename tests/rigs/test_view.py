"""The live view: overlay geometry through a y-down calibration, the web page's endpoints over
HTTP, the page in a real headless Chromium, and the run's video read back."""

from __future__ import annotations

import http.client
import json
import shutil
import socket
import threading
import time
import urllib.error
import urllib.request

import cv2
import numpy as np
import pytest

from swarm_rl.rigs.calibration import Calibration
from swarm_rl.rigs.view import (COLOURS, STATUS_FIELDS, LiveView, LiveViewConfig, OverlayConfig,
                                VideoRecorder, ViewState, draw_overlay, scale_bar_um)

H_PX, W_PX = 800, 900


# 2 px per um, um origin at column 300 / row 400, image y down, no rotation: the pixels the tests
# expect are written out by hand in _expected_px, independently of the calibration's code
CAL = Calibration(um_per_px=0.5, offset_um=(-150.0, 200.0), y_down=True)


def _blank(grey=30):
    return np.full((H_PX, W_PX), grey, np.uint8)


def _colour_at(img, xy_px):
    col, row = (int(round(v)) for v in xy_px)
    return tuple(int(c) for c in img[row, col])


def _expected_px(x_um, y_um):
    """The pixel written out by hand for this stand-in: column right, row down."""
    return 300.0 + 2.0 * x_um, 400.0 - 2.0 * y_um


# ---------------------------------------------------------------- overlay geometry


def test_spot_lands_on_its_calibrated_pixel_not_on_the_mirrored_ones():
    spot_um = (120.0, 80.0)  # off both axes: a sign error in x or y moves it
    vs = ViewState(spot_pos_um=[spot_um], spot_power_uw=[2.7])
    img = draw_overlay(_blank(), CAL, vs)
    assert _colour_at(img, _expected_px(*spot_um)) == COLOURS["spot"]
    for mirrored_um in [(120.0, -80.0), (-120.0, 80.0), (80.0, 120.0)]:
        assert _colour_at(img, _expected_px(*mirrored_um)) == (30, 30, 30), mirrored_um


def test_expected_pixels_are_the_calibrations():
    np.testing.assert_allclose(CAL.um_to_px([[120.0, 80.0]]), [_expected_px(120.0, 80.0)])


def test_rotated_calibration_moves_spot_and_heading_alike():
    cal = Calibration(um_per_px=0.5, rotation_rad=0.4, offset_um=(-150.0, 200.0))
    heading = 2.0  # rad, CCW in um
    vs = ViewState(pose_um=[[60.0, 40.0, heading]], spot_pos_um=[[-70.0, 90.0]],
                   spot_power_uw=[2.7])
    img = draw_overlay(_blank(), cal, vs, OverlayConfig(heading_length_um=8.0, label_robots=False))
    assert _colour_at(img, cal.um_to_px(np.array([-70.0, 90.0]))) == COLOURS["spot"]
    assert _colour_at(img, cal.um_to_px(np.array([-70.0, -90.0]))) == (30, 30, 30)
    # the tick runs along the calibration's own angle conversion (a separate code path)
    centre_px = cal.um_to_px(np.array([60.0, 40.0]))
    a_px = float(cal.angle_um_to_px(heading))
    along_px = centre_px + 10.0 * np.array([np.cos(a_px), np.sin(a_px)])  # 5 um out
    mirrored_px = centre_px + 10.0 * np.array([np.cos(a_px), -np.sin(a_px)])
    assert _colour_at(img, along_px) == COLOURS["heading"]
    assert _colour_at(img, mirrored_px) == (30, 30, 30)


def test_heading_tick_points_counter_clockwise_in_um_frame():
    # heading pi/2 is +y in um: up in the image (smaller row); pi is -x: left
    vs = ViewState(pose_um=[[-60.0, 50.0, np.pi / 2], [100.0, -40.0, np.pi]],
                   spot_pos_um=np.zeros((0, 2)))
    img = draw_overlay(_blank(), CAL, vs, OverlayConfig(heading_length_um=8.0))
    c0, c1 = _expected_px(-60.0, 50.0), _expected_px(100.0, -40.0)
    # 5 um along the heading: inside the 8 um tick and outside the 3 um ring
    assert _colour_at(img, (c0[0], c0[1] - 10)) == COLOURS["heading"]
    assert _colour_at(img, (c0[0], c0[1] + 10)) == (30, 30, 30)
    assert _colour_at(img, (c1[0] - 10, c1[1])) == COLOURS["heading"]
    assert _colour_at(img, (c1[0] + 10, c1[1])) == (30, 30, 30)
    # the ring at the robot radius (3 um = 6 px), on the side away from the tick
    assert _colour_at(img, (c0[0] + 6, c0[1])) == COLOURS["robot"]


def test_absent_robots_are_not_drawn_and_may_be_nan():
    vs = ViewState(pose_um=[[0.0, 0.0, 0.0], [np.nan, np.nan, np.nan], [50.0, 50.0, 0.0]],
                   present=[True, False, False])
    img = draw_overlay(_blank(), CAL, vs, OverlayConfig(label_robots=False))
    assert _colour_at(img, _expected_px(3.0, 0.0)) == COLOURS["heading"]
    assert _colour_at(img, _expected_px(53.0, 50.0)) == (30, 30, 30)


def test_only_overridden_robots_get_the_highlight():
    vs = ViewState(pose_um=[[-80.0, 60.0, 0.0], [80.0, -60.0, 0.0]], overridden=[False, True])
    img = draw_overlay(_blank(), CAL, vs, OverlayConfig(label_robots=False))
    # the highlight ring sits outside the 6 px robot ring; sample straight below each centre
    def ring_colours(x_um, y_um):
        cx, cy = _expected_px(x_um, y_um)
        return {_colour_at(img, (cx, cy + d)) for d in range(7, 14)}
    assert COLOURS["overridden"] in ring_colours(80.0, -60.0)
    assert COLOURS["overridden"] not in ring_colours(-80.0, 60.0)


def test_rod_ends_and_centre_through_the_calibration():
    # a rod at 30 deg CCW: its +end is up-right in the image
    phi = np.pi / 6
    vs = ViewState(rod_pose_um=[[20.0, -30.0, phi]], rod_length_um=96.0)
    img = draw_overlay(_blank(), CAL, vs)
    end_um = np.array([20.0, -30.0]) + 44.0 * np.array([np.cos(phi), np.sin(phi)])  # 4 um inside
    assert _colour_at(img, _expected_px(*end_um)) == COLOURS["rod"]
    mirrored_um = np.array([20.0, -30.0]) + 44.0 * np.array([np.cos(phi), -np.sin(phi)])
    assert _colour_at(img, _expected_px(*mirrored_um)) == (30, 30, 30)
    beyond_um = np.array([20.0, -30.0]) + 52.0 * np.array([np.cos(phi), np.sin(phi)])
    assert _colour_at(img, _expected_px(*beyond_um)) == (30, 30, 30)


def test_field_of_view_and_margin_outlines():
    vs = ViewState(fov_um=(-100.0, -120.0, 200.0, 170.0), fov_margin_um=20.0)  # no symmetry
    img = draw_overlay(_blank(), CAL, vs)
    # points on the left edge and on the margin's top and bottom edges
    assert _colour_at(img, _expected_px(-100.0, 40.0)) == COLOURS["fov"]
    assert _colour_at(img, _expected_px(60.0, 150.0)) == COLOURS["margin"]
    assert _colour_at(img, _expected_px(60.0, -100.0)) == COLOURS["margin"]
    for y_um in (0.0, -150.0, 100.0):  # inside, and the y-mirrored margin edges
        assert _colour_at(img, _expected_px(60.0, y_um)) == (30, 30, 30)


def test_progress_bar_fills_with_the_time_in_the_action():
    vs = ViewState(action_index=4, action_time_s=2.5, action_period_s=10.0)
    img = draw_overlay(_blank(), CAL, vs)
    rows, cols = np.nonzero((img == COLOURS["progress"]).all(axis=2))
    grey = np.nonzero((img == COLOURS["progress_bg"]).all(axis=2))[1]
    filled, total = np.ptp(cols) + 1, grey.max() - cols.min() + 1
    assert filled / total == pytest.approx(0.25, abs=0.01)  # bar ends are rounded to whole px
    assert rows.min() > H_PX * 0.9  # along the bottom edge
    idle = draw_overlay(_blank(), CAL, ViewState())
    assert not (idle == COLOURS["progress"]).all(axis=2).any()


def test_scale_bar_is_a_round_length_measured_through_the_calibration():
    assert scale_bar_um(2.0, 900) == 100.0  # a fifth of 900 px is 90 um; 100 is the round one
    assert scale_bar_um(1.4, 1024) == 200.0  # 146 um -> 200 (log-nearest of 100, 200, 500)
    assert scale_bar_um(20.0, 1000) == 10.0
    img = draw_overlay(_blank(0), CAL, ViewState())
    white = (img == COLOURS["text"]).all(axis=2)
    # the bar is the widest white run on the bottom rows; 100 um at 2 px/um
    runs = [np.count_nonzero(white[r, W_PX // 2:]) for r in range(H_PX - 40, H_PX)]
    assert max(runs) == pytest.approx(200, abs=1)  # sub-pixel ends: at most one px either way
    with pytest.raises(ValueError, match="px_per_um"):
        scale_bar_um(0.0, 100)


def test_overlay_makes_a_new_bgr_image_from_grey_or_bgr():
    grey = _blank()
    out = draw_overlay(grey, CAL, ViewState(spot_pos_um=[[10.0, 10.0]], spot_power_uw=[1.0]))
    assert out.shape == (H_PX, W_PX, 3) and out.dtype == np.uint8
    assert (grey == 30).all()
    bgr = np.full((H_PX, W_PX, 3), 7, np.uint8)
    draw_overlay(bgr, CAL, ViewState(spot_pos_um=[[10.0, 10.0]], spot_power_uw=[1.0]))
    assert (bgr == 7).all()


def test_overlay_shows_uint16_frames_full_scale():
    frame = np.full((H_PX, W_PX), 65535, np.uint16)
    frame[:, : W_PX // 2] = 257 * 100
    out = draw_overlay(frame, CAL, ViewState())
    assert tuple(out[H_PX // 2, 10]) == (100, 100, 100)
    assert tuple(out[H_PX // 2, W_PX - 10]) == (255, 255, 255)


def test_status_text_is_drawn_top_left():
    plain = draw_overlay(_blank(0), CAL, ViewState())
    text = draw_overlay(_blank(0), CAL, ViewState(status_text="laser ON\nrobots 30"))
    diff = np.nonzero((plain != text).any(axis=2))
    assert diff[0].size and diff[0].max() < H_PX // 4 and diff[1].max() < W_PX // 2


@pytest.mark.parametrize("frame, error", [
    (np.zeros((10, 10), np.float32), TypeError),
    (np.zeros((10, 10), np.int16), TypeError),
    (np.zeros((10, 10, 4), np.uint8), ValueError),
    (np.zeros((0, 10), np.uint8), ValueError),
    ([[0, 0]], TypeError),
])
def test_overlay_rejects_bad_frames(frame, error):
    with pytest.raises(error, match="frame"):
        draw_overlay(frame, CAL, ViewState())


@pytest.mark.parametrize("kwargs, match", [
    (dict(pose_um=np.zeros((2, 2))), "pose_um"),
    (dict(pose_um=[[np.nan, 0.0, 0.0]]), "finite"),
    (dict(pose_um=np.zeros((2, 3)), present=[True]), "present"),
    (dict(pose_um=np.zeros((2, 3)), present=[1, 0]), "present"),
    (dict(spot_pos_um=[[0.0, 0.0]], spot_power_uw=[1.0, 2.0]), "spot_power_uw"),
    (dict(spot_pos_um=[[0.0, 0.0]], spot_power_uw=[-1.0]), "spot_power_uw"),
    (dict(pose_um=np.zeros((1, 3)), spot_pos_um=[[0.0, 0.0]], spot_power_uw=[1.0],
          spot_owner=[1]), "spot_owner"),
    (dict(rod_pose_um=[[0.0, 0.0, 0.0]], rod_length_um=0.0), "rod_length_um"),
    (dict(fov_um=(0.0, 0.0, -1.0, 1.0)), "fov_um"),
    (dict(fov_um=(0.0, 0.0, 10.0, 10.0), fov_margin_um=5.0), "fov_margin_um"),
    (dict(action_index=1.5), "action_index"),
    (dict(action_time_s=-1.0), "action_time_s"),
    (dict(action_period_s=0.0), "action_period_s"),
    (dict(status_text=3), "status_text"),
])
def test_view_state_rejects_bad_input(kwargs, match):
    with pytest.raises((ValueError, TypeError), match=match):
        ViewState(**kwargs)


def test_view_state_arrays_are_read_only_copies():
    pose = np.zeros((1, 3))
    vs = ViewState(pose_um=pose)
    pose[0, 0] = 5.0
    assert vs.pose_um[0, 0] == 0.0 and not vs.pose_um.flags.writeable


# ---------------------------------------------------------------- web page over HTTP


def _get(url, timeout=5.0):
    with urllib.request.urlopen(url, timeout=timeout) as r:
        return r.status, r.headers, r.read()


def _read_part(resp):
    """The next JPEG of a multipart/x-mixed-replace body, decoded. Parts are delimited by the
    boundary alone (each part's headers are sent ahead of its data); a stray "\r\n--frame" inside
    a JPEG is one chance in 2**72 per byte."""
    buf = resp._view_buf if hasattr(resp, "_view_buf") else b""
    head = b"--frame\r\nContent-Type: image/jpeg\r\n\r\n"
    while True:
        start = buf.find(head)
        end = buf.find(b"\r\n" + head, start + len(head)) if start >= 0 else -1
        if end >= 0:
            resp._view_buf = buf[end + 2:]
            data = buf[start + len(head):end]
            return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        chunk = resp.read1(65536)
        assert chunk, "the stream ended"
        buf += chunk


@pytest.fixture
def view():
    with LiveView(LiveViewConfig(status_poll_s=0.1)) as v:
        yield v


@pytest.fixture(scope="module")
def shared_view():
    """One view for the tests that only see publish() refuse input (closing costs a poll)."""
    with LiveView() as v:
        yield v


def test_page_status_and_404(view):
    assert view.url.startswith("http://127.0.0.1:") and not view.url.endswith(":0/")
    status, headers, body = _get(view.url)
    assert status == 200 and headers["Content-Type"].startswith("text/html")
    page = body.decode()
    assert 'img.src = "/stream.mjpg"' in page and "/status.json" in page
    for key, *_ in STATUS_FIELDS:
        assert f'id="f-{key}"' in page
    view.publish(np.zeros((20, 30, 3), np.uint8),
                 {"action_index": np.int64(7), "laser_on": True, "laser_duty": 0.25,
                  "frame_rate_hz": float("nan"), "last_warning": "robot 3 lost"})
    data = json.loads(_get(view.url + "status.json")[2])
    assert data["status"] == {"action_index": 7, "laser_on": True, "laser_duty": 0.25,
                              "frame_rate_hz": None, "last_warning": "robot 3 lost"}
    assert data["view"]["frames_published"] == 1 and data["view"]["frame_size"] == [30, 20]
    with pytest.raises(urllib.error.HTTPError) as err:
        _get(view.url + "nothing")
    assert err.value.code == 404


def test_stream_sends_the_latest_published_frame(view):
    view.publish(np.full((48, 64, 3), 200, np.uint8))
    with urllib.request.urlopen(view.url + "stream.mjpg", timeout=5.0) as resp:
        assert resp.headers["Content-Type"] == "multipart/x-mixed-replace; boundary=frame"
        first = _read_part(resp)
        assert first.shape == (48, 64, 3)
        assert abs(float(first.mean()) - 200) < 3  # JPEG of a flat image: a level or two off
        view.publish(np.full((48, 64, 3), 60, np.uint8))
        second = _read_part(resp)
        assert abs(float(second.mean()) - 60) < 3  # as above


def test_stream_before_any_frame_shows_the_placeholder(view):
    with urllib.request.urlopen(view.url + "stream.mjpg", timeout=5.0) as resp:
        assert _read_part(resp).shape == (480, 640, 3)


@pytest.mark.parametrize("status, error, match", [
    ({"action": 3}, ValueError, "unknown key 'action'"),
    ({"laser_on": 1}, TypeError, "laser_on"),
    ({"robots_lost": -1}, ValueError, "robots_lost"),
    ({"robots_lost": 1.5}, ValueError, "robots_lost"),
    ({"laser_duty": 1.5}, ValueError, "laser_duty"),
    ({"control_latency_ms": "fast"}, TypeError, "control_latency_ms"),
    ({"last_warning": 3}, TypeError, "last_warning"),
    ([("laser_on", True)], TypeError, "mapping"),
])
def test_publish_rejects_bad_status(shared_view, status, error, match):
    with pytest.raises(error, match=match):
        shared_view.publish(None, status)


@pytest.mark.parametrize("frame", [np.zeros((4, 4, 3), np.float64), np.zeros((4, 4, 2), np.uint8),
                                   np.zeros((0, 4, 3), np.uint8), "frame"])
def test_publish_rejects_bad_frames(shared_view, frame):
    with pytest.raises(ValueError, match="frame_bgr"):
        shared_view.publish(frame, {})


@pytest.mark.parametrize("kwargs, match", [
    (dict(host=""), "host"), (dict(host="bad host!"), "host"), (dict(host=None), "host"),
    (dict(port=-1), "port"), (dict(port=70000), "port"), (dict(port=True), "port"),
    (dict(port=80.0), "port"), (dict(jpeg_quality=0), "jpeg_quality"),
    (dict(jpeg_quality=101), "jpeg_quality"), (dict(max_connections=0), "max_connections"),
    (dict(status_poll_s=0.0), "status_poll_s"), (dict(client_timeout_s=float("inf")), "client_timeout_s"),
])
def test_config_rejects_bad_values(kwargs, match):
    with pytest.raises((ValueError, TypeError), match=match):
        LiveViewConfig(**kwargs)


def test_config_rejects_unknown_options():
    with pytest.raises(TypeError):
        LiveViewConfig(prot=8000)


def test_a_taken_port_is_a_clear_error(shared_view):
    port = int(shared_view.url.rsplit(":", 1)[1].strip("/"))
    with pytest.raises(OSError, match=f"127.0.0.1:{port}"):
        LiveView(LiveViewConfig(port=port))


def _close_within(view, timeout_s):
    closer = threading.Thread(target=view.close)
    closer.start()
    closer.join(timeout_s)
    return not closer.is_alive()


def _status(view):
    return json.loads(_get(view.url + "status.json")[2])


def _wait_for(predicate, timeout_s=10.0):
    """Poll ``predicate`` until true, failing after ``timeout_s`` (wall clock: threads serve)."""
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.01)


def test_a_stalled_client_neither_blocks_publish_nor_close():
    view = LiveView(LiveViewConfig(client_timeout_s=60.0))  # the stall must not end by timeout
    host, port = view.url[len("http://"):].strip("/").split(":")
    stalled = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    try:
        stalled.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)  # before connect: a small window
        stalled.settimeout(5.0)
        stalled.connect((host, int(port)))
        stalled.sendall(b"GET /stream.mjpg HTTP/1.0\r\n\r\n")  # and never read
        noise = np.random.default_rng(0).integers(0, 256, (1024, 1024, 3), dtype=np.uint8)
        # ~2 MB JPEGs; each one encoded (so offered to the stalled client) before the next:
        # far more than the socket buffers hold, so its handler ends up stuck in a write
        for k in range(8):
            view.publish(np.roll(noise, k, axis=0), {"action_index": k})
            _wait_for(lambda: _status(view)["view"]["frames_encoded"] == k + 1)
        for k in range(8, 40):  # the loop goes on publishing regardless
            view.publish(noise, {"action_index": k})
        assert _status(view)["status"]["action_index"] == 39
        assert _status(view)["view"]["stream_clients"] == 1
        # bounded: close wakes the handler stuck writing to the stalled socket
        assert _close_within(view, 15.0), "close() hung on a stalled client"
    finally:
        stalled.close()
        view.close()
    with pytest.raises(OSError):
        socket.create_connection((host, int(port)), timeout=2.0).close()  # the port is closed
    with pytest.raises(RuntimeError, match="after close"):
        view.publish(None, {})


def test_connections_beyond_the_limit_are_refused():
    with LiveView(LiveViewConfig(max_connections=2)) as view:
        streams = [urllib.request.urlopen(view.url + "stream.mjpg", timeout=5.0) for _ in range(2)]
        try:
            for s in streams:
                _read_part(s)  # both are being served
            with pytest.raises((urllib.error.URLError, http.client.HTTPException, ConnectionError)):
                _get(view.url + "status.json")
        finally:
            for s in streams:
                s.close()


# ---------------------------------------------------------------- the page in a real browser


def _chromium():
    """Playwright's sync API and the system Chromium, or a skip naming what is missing."""
    sync_api = pytest.importorskip(
        "playwright.sync_api", reason="playwright is not installed (pip install -e '.[test]')")
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    if exe is None:
        pytest.skip("no system chromium (Debian: apt-get install chromium); Playwright's own "
                    "browser download is not used")
    return sync_api, exe


def test_page_in_headless_chromium_shows_stream_and_live_status():
    sync_api, exe = _chromium()
    with LiveView(LiveViewConfig(status_poll_s=0.1)) as view, sync_api.sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=exe, headless=True,
                                     args=["--no-sandbox", "--disable-gpu"])
        try:
            page = browser.new_page()
            page.set_default_timeout(15_000)  # every wait below is bounded by this
            page.goto(view.url)
            view.publish(np.full((240, 320, 3), 90, np.uint8), {"action_index": 5, "laser_on": False})
            page.wait_for_function("document.getElementById('stream').naturalWidth === 320")
            page.wait_for_function("document.getElementById('f-action_index').textContent === '5'")
            assert page.inner_text("#f-laser_on") == "off"
            # values and frames published after the page loaded reach it
            view.publish(np.full((300, 400, 3), 90, np.uint8),
                         {"action_index": 6, "laser_on": True, "laser_duty": 0.5,
                          "last_warning": "<b>robot 3</b> lost"})
            page.wait_for_function("document.getElementById('f-action_index').textContent === '6'")
            page.wait_for_function("document.getElementById('stream').naturalWidth === 400")
            assert page.inner_text("#f-laser_on") == "ON"
            assert page.inner_text("#f-laser_duty") == "50.0 %"
            assert page.inner_text("#f-last_warning") == "<b>robot 3</b> lost"  # text, not markup
        finally:
            browser.close()


# ---------------------------------------------------------------- the run's video


def test_video_round_trip(tmp_path):
    path = tmp_path / "run.mp4"
    levels = [40, 80, 120, 160, 200, 240]
    with VideoRecorder(path, fps=3.3) as rec:
        for level in levels:
            rec.write(np.full((48, 64, 3), level, np.uint8))
        assert rec.frames_written == len(levels)
    cap = cv2.VideoCapture(str(path))
    try:
        assert cap.isOpened()
        frames = []
        while len(frames) < 20:
            ok, frame = cap.read()
            if not ok:
                break
            frames.append(frame)
        assert cap.get(cv2.CAP_PROP_FPS) == pytest.approx(3.3, abs=0.05)  # stored as a rational
    finally:
        cap.release()
    assert len(frames) == len(levels)
    assert all(f.shape == (48, 64, 3) for f in frames)
    means = [float(f.mean()) for f in frames]
    np.testing.assert_allclose(means, levels, atol=6)  # mp4v is lossy; flat frames stay close


def test_video_pads_odd_sizes_instead_of_cropping(tmp_path):
    frame = np.full((17, 33, 3), 100, np.uint8)
    frame[:, -1] = 250  # the last column: lost if the codec cropped to 32 wide
    with VideoRecorder(tmp_path / "odd.mp4", fps=5.0) as rec:
        rec.write(frame)
    cap = cv2.VideoCapture(str(tmp_path / "odd.mp4"))
    ok, back = cap.read()
    cap.release()
    assert ok and back.shape == (18, 34, 3)
    assert back[:17, 32].mean() > 200  # lossy, but a bright column stays bright
    assert back[:17, :30].mean() == pytest.approx(100, abs=8)  # mp4v is lossy; a flat area stays close


def test_video_refuses_to_overwrite(tmp_path):
    path = tmp_path / "run.mp4"
    path.write_bytes(b"earlier run")
    with pytest.raises(FileExistsError, match="overwrite"):
        VideoRecorder(path, fps=5.0)
    assert path.read_bytes() == b"earlier run"
    with VideoRecorder(path, fps=5.0, overwrite=True) as rec:
        rec.write(np.zeros((16, 16, 3), np.uint8))
    assert path.read_bytes() != b"earlier run"


def test_video_file_appearing_after_construction_is_not_overwritten(tmp_path):
    path = tmp_path / "run.mp4"
    rec = VideoRecorder(path, fps=5.0)
    path.write_bytes(b"someone else")
    with pytest.raises(FileExistsError):
        rec.write(np.zeros((16, 16, 3), np.uint8))
    assert path.read_bytes() == b"someone else"


def test_video_frames_must_keep_their_size(tmp_path):
    with VideoRecorder(tmp_path / "run.mp4", fps=5.0) as rec:
        rec.write(np.zeros((32, 48, 3), np.uint8))
        with pytest.raises(ValueError, match="48x32"):
            rec.write(np.zeros((32, 50, 3), np.uint8))
        with pytest.raises(TypeError, match="uint8"):
            rec.write(np.zeros((32, 48, 3), np.float32))
    with pytest.raises(RuntimeError, match="after close"):
        rec.write(np.zeros((32, 48, 3), np.uint8))


def test_video_without_frames_writes_nothing(tmp_path):
    VideoRecorder(tmp_path / "run.mp4", fps=5.0).close()
    assert not (tmp_path / "run.mp4").exists()


@pytest.mark.parametrize("kwargs, error", [
    (dict(path="run.avi", fps=5.0), ValueError), (dict(path="run.mp4", fps=0.0), ValueError),
    (dict(path="run.mp4", fps=float("nan")), ValueError),
    (dict(path="no/such/dir/run.mp4", fps=5.0), FileNotFoundError),
])
def test_video_rejects_bad_arguments(tmp_path, kwargs, error):
    kwargs["path"] = tmp_path / kwargs["path"]
    with pytest.raises(error):
        VideoRecorder(**kwargs)
