"""Detection accuracy on synthetic frames of known truth, identities, and every bad input."""


import warnings

import cv2
import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment

from swarm_rl.rigs.calibration import Calibration
from swarm_rl.rigs.camera import CameraConfig, MicroscopeCamera
from swarm_rl.rigs.tracking import (Detections, Tracker, TrackingConfig, TrackingWarning, detect)

CAL = Calibration(0.5, rotation_rad=0.0, offset_um=(-64.0, 64.0))  # 256 px = 128 um field
SHAPE = (256, 256)


def _scene(rng):
    """12 robots on a jittered grid, two of them touching, and a rod along the bottom."""
    g = np.stack(np.meshgrid([-45.0, -20.0, 5.0, 30.0], [50.0, 25.0, 0.0]), -1).reshape(-1, 2)
    xy = g + rng.uniform(-2, 2, g.shape)
    xy[1] = xy[0] + [6.2, 0.0]  # touching pair
    robots = np.c_[xy, rng.uniform(-np.pi, np.pi, len(xy))]
    rods = np.array([[0.0, -35.0, 0.15]])
    return robots, rods


def _match(truth, found):
    d = np.hypot(truth[:, None, 0] - found[None, :, 0], truth[:, None, 1] - found[None, :, 1])
    r, c = linear_sum_assignment(d)
    ok = d[r, c] < 3.0
    return r[ok], c[ok], d[r, c][ok]


def test_accuracy_on_known_frames():
    rng = np.random.default_rng(0)
    cam = MicroscopeCamera(CAL, SHAPE, seed=1)
    pos, ori = [], []
    for _ in range(3):
        robots, rods = _scene(rng)
        det = detect(cam.render(robots, rods), CAL)
        r, c, d = _match(robots, det.robots_um)
        assert len(r) == len(robots) and len(det.robots_um) == len(robots)  # recall 1, no false ones
        pos += list(d)
        e = det.robots_um[c, 2] - robots[r, 2]
        ori += list(np.degrees(np.abs(np.angle(np.exp(1j * e)))))
        assert len(det.rods_um) == 1
        assert np.hypot(*(det.rods_um[0, :2] - rods[0, :2])) < 0.3  # the rod-centre bound
        dphi = (det.rods_um[0, 2] - rods[0, 2] + np.pi / 2) % np.pi - np.pi / 2
        assert abs(np.degrees(dphi)) < 0.5  # the rod-angle bound
        assert (det.robot_quality > 0.5).all()
    # the bounds (median 0.1 um, 5 deg); the max bound 0.3 um is its 95th percentile
    assert np.median(pos) < 0.1 and np.max(pos) < 0.3
    assert np.median(ori) < 5.0 and np.max(ori) < 15.0


def test_cap_trails_flips_the_heading():
    robots = np.array([[0.0, 0.0, 0.7], [20.0, 10.0, -2.0]])
    for trails in (True, False):
        cam = MicroscopeCamera(CAL, SHAPE, CameraConfig(cap_trails=trails), seed=2)
        frame = cam.render(robots)
        right = detect(frame, CAL, TrackingConfig(cap_trails=trails)).robots_um
        wrong = detect(frame, CAL, TrackingConfig(cap_trails=not trails)).robots_um
        r, c, _ = _match(robots, right)
        assert np.allclose(np.angle(np.exp(1j * (right[c, 2] - robots[r, 2]))), 0, atol=0.1)
        assert np.allclose(np.abs(np.angle(np.exp(1j * (wrong[c, 2] - robots[r, 2])))), np.pi, atol=0.1)


def test_rotated_calibration_reports_um_frame():
    cal = Calibration(0.5, rotation_rad=2.0, offset_um=(30.0, -20.0))
    robots = np.array([[30.0 + 10.0, -20.0 - 15.0, 1.0]])
    cam = MicroscopeCamera(cal, SHAPE, seed=0)
    centre = cal.px_to_um([128.0, 128.0])
    robots[:, :2] = centre + [10.0, -15.0]
    det = detect(cam.render(robots), cal)
    assert det.robots_um.shape == (1, 3)
    assert np.allclose(det.robots_um[0, :2], robots[0, :2], atol=0.3)  # position target's p95
    assert abs(np.angle(np.exp(1j * (det.robots_um[0, 2] - 1.0)))) < np.radians(15)


# ------------------------------------------------------------------------------ bad frames
def test_malformed_frames_raise():
    with pytest.raises(ValueError, match="empty"):
        detect(np.zeros((0, 0), np.uint8), CAL)
    with pytest.raises(ValueError, match="2-D grayscale"):
        detect(np.zeros((64, 64, 3), np.uint8), CAL)
    with pytest.raises(TypeError, match="dtype"):
        detect(np.zeros((64, 64), np.int64), CAL)
    with pytest.raises(TypeError, match="numpy array"):
        detect([[0, 1], [2, 3]], CAL)
    f = np.full((64, 64), 0.5, np.float32)
    f[3, 4] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        detect(f, CAL)
    with pytest.raises(ValueError, match="smaller"):
        detect(np.full((10, 10), 100, np.uint8), CAL)


@pytest.mark.parametrize("value,what", [(0, "black"), (255, "constant"), (128, "constant")])
def test_unreadable_frames_warn_and_find_nothing(value, what):
    with pytest.warns(TrackingWarning, match=what):
        det = detect(np.full(SHAPE, value, np.uint8), CAL)
    assert det.robots_um.shape == (0, 3) and det.rods_um.shape == (0, 3)


def test_saturated_and_dark_frames_warn():
    frame = np.full(SHAPE, 255, np.uint8)
    frame[::2] = 254  # not constant, but saturated
    with pytest.warns(TrackingWarning, match="saturated"):
        assert len(detect(frame, CAL).robots_um) == 0
    rng = np.random.default_rng(0)
    dark = rng.integers(0, 2, SHAPE).astype(np.uint8)
    with pytest.warns(TrackingWarning, match="black"):
        assert len(detect(dark, CAL).robots_um) == 0


@pytest.mark.parametrize("dtype,top", [(np.uint8, 256), (np.uint16, 65536), (np.float32, 1.0)])
def test_the_frame_tests_median_is_numpys(dtype, top):
    # the black / saturated tests read the median of a sparse sample: integer frames take it
    # from a histogram, which must give np.median's value (odd and even counts, ties, one value)
    from swarm_rl.rigs.tracking import _sparse_median

    rng = np.random.default_rng(3)
    for shape in [(1024, 1024), (7, 8), (15, 15), (100, 3), (1, 1)]:
        for constant in (False, True):
            frame = (rng.random(shape) * top).astype(dtype)
            if constant:
                frame[:] = frame.flat[0]
            assert _sparse_median(frame) == float(np.median(frame[::7, ::7]))


def test_float_frames_work():
    cam = MicroscopeCamera(CAL, SHAPE, seed=0)
    robots = np.array([[0.0, 0.0, 0.3]])
    frame = cam.render(robots).astype(np.float32) / 255.0
    det = detect(frame, CAL)
    assert np.allclose(det.robots_um[:, :2], robots[:, :2], atol=0.3)  # position target's p95


def test_bubble_flags_robots_near_it():
    cam = MicroscopeCamera(CAL, SHAPE, seed=0)
    robots = np.array([[-20.0, 0.0, 0.0], [40.0, 40.0, 1.0]])
    frame = cam.render(robots).astype(np.float32)
    yy, xx = np.mgrid[:256, :256]
    bubble = np.hypot(xx - 95, yy - 128) < 30  # 15 um bubble touching the first robot
    frame[bubble] *= 0.3
    with pytest.warns(TrackingWarning, match="bubble"):
        det = detect(np.clip(frame, 0, 255).astype(np.uint8), CAL)
    r, c, _ = _match(robots, det.robots_um)
    far = c[r == 1]
    assert len(far) == 1 and det.robot_quality[far[0]] > 0.5
    near = c[r == 0]
    assert len(near) == 0 or det.robot_quality[near[0]] < 0.5


def test_rod_leaving_the_field_is_flagged():
    cam = MicroscopeCamera(CAL, SHAPE, seed=0)
    rods = np.array([[-64.0 + 20.0, 0.0, 0.0]])  # centre 20 um inside the left edge: half outside
    with pytest.warns(TrackingWarning, match="frame edge"):
        det = detect(cam.render(np.zeros((0, 3)), rods), CAL)
    assert len(det.rods_um) == 1 and det.rod_quality[0] < 0.5


# ------------------------------------------------------------------------------ tracker
def _moving(k):
    """Six robots drifting right by 1 um per frame, one rod turning 0.1 rad per frame."""
    base = np.array([[-40.0, 30.0], [-15.0, 30.0], [10.0, 30.0], [-40.0, 0.0], [-15.0, 0.0], [10.0, 0.0]])
    xy = base + [1.0 * k, 0.0]
    theta = np.linspace(-2.5, 2.5, 6) + 0.05 * k
    return np.c_[xy, theta], np.array([[0.0, -35.0, 2.9 + 0.1 * k]])


def test_identities_through_lost_and_found():
    cam = MicroscopeCamera(CAL, SHAPE, seed=5)
    tracker = Tracker(CAL, n_max=8, max_step_um=3.0, keep_frames=3)
    slot_of = None
    kinds = []
    for k in range(8):
        robots, rods = _moving(k)
        shown = np.ones(6, bool)
        if k in (3, 4):
            shown[2] = False  # robot 2 vanishes for two frames (out of focus)
        state = tracker.update(cam.render(robots[shown], rods), t_s=0.3 * k)
        kinds += [(e.kind, e.slot) for e in state.events]
        if slot_of is None:
            d = np.hypot(*(state.robots_um[:, None, :2] - robots[None, :, :2]).transpose(2, 0, 1))
            slot_of = np.nanargmin(np.where(np.isnan(d), np.inf, d), axis=0)
            assert len(set(slot_of)) == 6
        seen = np.flatnonzero(shown)
        assert state.present[slot_of[seen]].all()
        assert np.allclose(state.robots_um[slot_of[seen], :2], robots[seen, :2], atol=0.3)
        if not shown[2]:
            assert not state.present[slot_of[2]] and state.assigned[slot_of[2]]
        # the rod angle is unwrapped: no pi jump when phi passes pi
        assert abs(state.rods_um[0, 2] - rods[0, 2]) < np.radians(0.5)
    assert ("lost", int(slot_of[2])) in kinds and ("found", int(slot_of[2])) in kinds
    assert not any(kind in ("freed", "ambiguous", "overflow") for kind, _ in kinds)


def _det(xy):
    xy = np.asarray(xy, float)
    return Detections(np.c_[xy, np.zeros(len(xy))], np.ones(len(xy)), np.zeros((0, 3)), np.zeros(0),
                      xy.copy())


def test_slot_freed_after_keep_frames_and_overflow():
    tracker = Tracker(CAL, n_max=2, max_step_um=2.0, keep_frames=1)
    tracker.update_detections(_det([[0, 0], [10, 0]]), 0.0)
    s = tracker.update_detections(_det([[0, 0]]), 1.0)
    assert [e.kind for e in s.events] == ["lost"]
    s = tracker.update_detections(_det([[0, 0]]), 2.0)
    assert [e.kind for e in s.events] == ["freed"] and s.assigned.sum() == 1
    with pytest.warns(TrackingWarning, match="slots"):
        s = tracker.update_detections(_det([[0, 0], [20, 0], [30, 0]]), 3.0)
    assert sorted(e.kind for e in s.events) == ["new", "overflow"]
    assert np.allclose(s.robots_um[0, :2], [0, 0])  # the kept robot keeps its slot


def test_ambiguous_links_are_flagged_not_swapped_silently():
    tracker = Tracker(CAL, n_max=2, max_step_um=4.0)
    tracker.update_detections(_det([[0, 0], [3.0, 0]]), 0.0)
    with pytest.warns(TrackingWarning, match="ambiguous"):
        s = tracker.update_detections(_det([[1.4, 0], [1.6, 0]]), 1.0)
    assert {e.kind for e in s.events} == {"ambiguous"} and (s.quality[s.present] < 0.5).all()


def test_tracker_bad_arguments():
    with pytest.raises(ValueError, match="n_max"):
        Tracker(CAL, n_max=0, max_step_um=1.0)
    with pytest.raises(ValueError, match="max_step_um"):
        Tracker(CAL, n_max=3, max_step_um=-1.0)
    tracker = Tracker(CAL, n_max=3, max_step_um=1.0)
    tracker.update_detections(_det([[0, 0]]), 1.0)
    with pytest.raises(ValueError, match="increase"):
        tracker.update_detections(_det([[0, 0]]), 1.0)
    with pytest.raises(ValueError, match="TrackingConfig.min_quality"):
        TrackingConfig(min_quality=2.0)
    with pytest.raises(TypeError):
        TrackingConfig(cap_leads=True)


def test_robots_packed_along_the_rod_are_found():
    """Two rows touching each other and the rod (the task's hard case): deblending finds them."""
    rng = np.random.default_rng(4)
    rod = np.array([[0.0, -20.0, 0.0]])
    xs = np.arange(-45.0, 46.0, 6.15)
    rows = [np.c_[xs, np.full_like(xs, -20.0 + side * 6.15)] for side in (1, -1)]
    rows.append(np.c_[xs[:-1] + 3.075, np.full(len(xs) - 1, -20.0 + 6.15 + 5.33)])  # second row, hexagonal
    lone = np.c_[np.arange(-50.0, 51.0, 14.0), np.full(8, 40.0)]
    xy = np.concatenate(rows + [lone])
    robots = np.c_[xy, rng.uniform(-np.pi, np.pi, len(xy))]
    cam = MicroscopeCamera(CAL, SHAPE, seed=6)
    det = detect(cam.render(robots, rod), CAL)
    r, c, d = _match(robots, det.robots_um)
    assert len(r) >= len(robots) - 1 and len(det.robots_um) <= len(r) + 1  # one miss or one extra at most
    assert np.percentile(d, 95) < 0.3  # the 95th-percentile bound
    assert abs(np.degrees((det.rods_um[0, 2] + np.pi / 2) % np.pi - np.pi / 2)) < 0.5  # rod-angle bound
    assert np.hypot(*(det.rods_um[0, :2] - rod[0, :2])) < 0.3  # rod-centre bound
    without = detect(cam.render(robots, rod), CAL, TrackingConfig(deblend_passes=0))
    assert len(_match(robots, without.robots_um)[0]) < len(r)  # the passes are what finds them


def test_hidden_rod_is_found_again_where_it_moved():
    tracker = Tracker(CAL, n_max=2, max_step_um=1.0)

    def rods(xy_phi):
        d = _det(np.zeros((0, 2)))
        d.rods_um = np.array([xy_phi], float)
        d.rod_quality = np.ones(1)
        return d

    tracker.update_detections(rods([0.0, 0.0, 3.1]), 0.0)
    for k in range(1, 4):  # hidden for three frames while it moves 2 um per frame
        s = tracker.update_detections(_det(np.zeros((0, 2))), float(k))
        assert not s.rod_present[0]
    s = tracker.update_detections(rods([8.0, 0.0, 0.05]), 4.0)  # 8 um away, phi wrapped past pi
    assert s.rod_present[0] and np.allclose(s.rods_um[0], [8.0, 0.0, np.pi + 0.05])


def _packed_group(k):
    """The packed scene of test_robots_packed_along_the_rod_are_found drifting 0.4 um and turning
    0.03 rad per frame: (robots (52, 3), rods (1, 3)) at frame k."""
    xs = np.arange(-45.0, 46.0, 6.15)
    rows = [np.c_[xs, np.full_like(xs, -20.0 + side * 6.15)] for side in (1, -1)]
    rows.append(np.c_[xs[:-1] + 3.075, np.full(len(xs) - 1, -20.0 + 6.15 + 5.33)])
    lone = np.c_[np.arange(-50.0, 51.0, 14.0), np.full(8, 40.0)]
    xy = np.concatenate(rows + [lone]) + [0.4 * k, 0.0]
    theta = np.random.default_rng(4).uniform(-np.pi, np.pi, len(xy)) + 0.03 * k
    return np.c_[xy, theta], np.array([[0.4 * k, -20.0, 0.0]])


def test_tracker_fitting_from_tracked_positions_matches_searching():
    """search_every > 1 (fit the tracked robots, search every few frames) finds and places
    what a search of every frame does, packed robots included, with the same identities."""
    cam = MicroscopeCamera(CAL, SHAPE, seed=6)
    frames = [cam.render(*_packed_group(k)) for k in range(6)]
    states = {}
    for every in (1, 4):
        tracker = Tracker(CAL, n_max=64, max_step_um=3.0, search_every=every)
        states[every] = [tracker.update(f, 0.3 * k) for k, f in enumerate(frames)]
    for k, (a, b) in enumerate(zip(states[1], states[4])):
        robots, rods = _packed_group(k)
        found = []
        for s in (a, b):
            r, c, d = _match(robots, s.robots_um[s.present])
            found.append(len(r))
            assert s.present.sum() == len(r)  # no false ones
            assert np.percentile(d, 95) < 0.3  # the 95th-percentile bound
            e = np.degrees(np.abs(np.angle(np.exp(1j * (s.robots_um[s.present][c, 2] - robots[r, 2])))))
            assert np.percentile(e, 95) < 15.0  # the orientation bound
            assert (s.quality[s.present] > 0.5).all()
        assert found[1] >= found[0] >= len(robots) - 1  # as many as a search finds (one miss at most, as above)
        assert np.array_equal(a.present, b.present)  # the same slots, hence the same identities
        # a search refits packed robots twice, the tracked path once: they differ by the fit's own
        # scatter (median well under the position target's median, none beyond its p95 much)
        diff = np.hypot(*(a.robots_um[a.present, :2] - b.robots_um[b.present, :2]).T)
        assert np.median(diff) < 0.05 and diff.max() < 0.4
        # between searches the rod is refined on the last search's flat field: its centroid along
        # the axis scatters by ~0.1 um rms with the flat field and with the columns robots hide,
        # either way; both must meet the rod bounds
        for s in (a, b):
            assert np.hypot(*(s.rods_um[0, :2] - rods[0, :2])) < 0.3  # the rod-centre bound
            dphi = (s.rods_um[0, 2] - rods[0, 2] + np.pi / 2) % np.pi - np.pi / 2
            assert abs(np.degrees(dphi)) < 0.5  # the rod-angle bound


def _states_equal(a, b) -> bool:
    return (np.array_equal(a.present, b.present) and np.array_equal(a.robots_um, b.robots_um, equal_nan=True)
            and np.array_equal(a.rods_um, b.rods_um, equal_nan=True) and np.array_equal(a.quality, b.quality))


def test_trackers_and_detect_keep_their_work_arrays_apart():
    """A search reuses its frame-sized work arrays, and a tracker's memory keeps one of them
    (the illumination) for the frames it fits locally: two trackers and plain detect() calls
    interleaved in one thread, on frames of other light and size, give what each alone gives."""
    cam = MicroscopeCamera(CAL, SHAPE, seed=6)
    frames = [cam.render(*_packed_group(k)) for k in range(4)]
    alone = Tracker(CAL, n_max=64, max_step_um=3.0, search_every=4)
    expected = [alone.update(f, 0.3 * k) for k, f in enumerate(frames)]
    assert not alone.last_searched  # the last frames were fitted locally, on the first one's light
    other_cam = MicroscopeCamera(CAL, SHAPE, CameraConfig(gradient=0.3), seed=9)  # other light
    other_frames = [other_cam.render(*_packed_group(k)) for k in range(4)]
    larger = MicroscopeCamera(CAL, (320, 288), seed=3).render(*_packed_group(0))
    a = Tracker(CAL, n_max=64, max_step_um=3.0, search_every=4)
    b = Tracker(CAL, n_max=64, max_step_um=3.0, search_every=1)  # a search every frame
    for k, (f, g) in enumerate(zip(frames, other_frames)):
        assert _states_equal(a.update(f, 0.3 * k), expected[k])
        detect(g, CAL)
        b.update(g, 0.3 * k)
        detect(larger, CAL)
    dark = (0.6 * frames[0]).astype(frames[0].dtype)
    # and detect() itself gives the same on the same frame, whatever ran in between
    first = detect(frames[0], CAL)
    detect(dark, CAL)
    again = detect(frames[0], CAL)
    assert np.array_equal(first.robots_um, again.robots_um) and np.array_equal(first.rods_um, again.rods_um)


def test_tracker_searches_at_once_when_a_newcomer_comes_into_view():
    """The sparse check of a locally fitted frame sees the newcomer's dark cap: that frame is
    searched, the newcomer gets a slot, the others keep theirs; quiet frames follow the schedule."""
    cam = MicroscopeCamera(CAL, SHAPE, seed=9)
    tracker = Tracker(CAL, n_max=8, max_step_um=3.0, search_every=3)
    robots = np.array([[-30.0, 20.0, 0.5], [20.0, -10.0, -1.0]])
    newcomer = np.array([[10.0, 30.0, 2.0]])
    seen, searched, why = [], [], []
    for k in range(7):
        shown = robots if k < 2 else np.r_[robots, newcomer]  # it appears in frame 2
        s = tracker.update(cam.render(shown), 0.3 * k)
        seen.append(int(s.present.sum()))
        searched.append(tracker.last_searched)
        why.append(tracker.last_fallback)
        r, c, _ = _match(shown, s.robots_um[s.present])
        slots = np.flatnonzero(s.present)[c[np.argsort(r)]]
        if k == 0:
            first = slots
        assert np.array_equal(slots[:2], first)  # identities kept
    assert seen == [2, 2, 3, 3, 3, 3, 3]
    # a search, a local fit, the newcomer's search, two local fits, the scheduled search, a local fit
    assert searched == [True, False, True, False, False, True, False]
    assert "dark" in why[2] and why[5] is None  # the scheduled search is no fallback
    with pytest.raises(ValueError, match="search_every"):
        Tracker(CAL, n_max=3, max_step_um=1.0, search_every=0)


def test_a_robot_that_leaves_its_patch_makes_the_tracker_search():
    """A robot that jumps 1.5 diameters between frames is not where its patch is: the frame is
    searched, and the robot keeps its slot (the link's reach allows the jump)."""
    cam = MicroscopeCamera(CAL, SHAPE, seed=11)
    tracker = Tracker(CAL, n_max=6, max_step_um=12.0, search_every=100)
    robots = np.array([[-40.0, 30.0, 0.3], [0.0, 0.0, 2.0], [35.0, -30.0, -1.2]])
    for k in range(4):
        if k == 2:
            robots[1, :2] += [9.0, 0.0]
        s = tracker.update(cam.render(robots), 0.3 * k)
        assert tracker.last_searched == (k in (0, 2))
        if k == 0:
            slots = np.flatnonzero(s.present)
        r, c, d = _match(robots, s.robots_um[s.present])
        assert len(r) == 3 and np.array_equal(np.flatnonzero(s.present)[c[np.argsort(r)]], slots)
        assert d.max() < 0.3  # the 95th-percentile bound
        if k:
            assert not any(e.kind in ("lost", "new") for e in s.events)
        if k == 2:
            assert "not found within a radius" in tracker.last_fallback
    assert tracker.last_fallback is None  # frame 3 is fitted locally again


@pytest.mark.parametrize("change,why", [("dim", "illumination"), ("no rod", "a rod"),
                                        ("crop", "shape"), ("black", "unreadable")])
def test_tracker_searches_when_the_frame_changes(change, why):
    cam = MicroscopeCamera(CAL, SHAPE, seed=12)
    tracker = Tracker(CAL, n_max=6, max_step_um=3.0, search_every=10)
    robots, rods = _moving(0)
    tracker.update(cam.render(robots, rods), 0.0)
    frame = cam.render(robots, np.zeros((0, 3)) if change == "no rod" else rods)
    if change == "dim":
        frame = (frame * 0.8).astype(np.uint8)
    elif change == "crop":
        frame = np.ascontiguousarray(frame[:-8])
    elif change == "black":
        frame = np.zeros_like(frame)
    if change == "black":  # the search says why it finds nothing
        with pytest.warns(TrackingWarning, match="black"):
            s = tracker.update(frame, 0.3)
    else:
        s = tracker.update(frame, 0.3)
    assert tracker.last_searched and why in tracker.last_fallback
    assert s.present.sum() == (0 if change == "black" else 6)  # the search finds them all
    assert s.rod_present[0] == (change not in ("no rod", "black"))


def _crowd_at_0p6(k):
    """30 robots at 0.6 um/px (the emulator's scale), 10 in a row touching a rod, drifting 0.3 um
    and turning 0.02 rad per frame (random directions, fixed seed): (robots (30, 3), rods (1, 3))."""
    rng = np.random.default_rng(21)
    row = np.c_[np.arange(-30.0, 31.0, 6.15)[:10], np.full(10, 6.0)]  # touching the rod and each other
    scattered = np.stack(np.meshgrid(np.linspace(-75, 75, 5), [-60.0, -35.0, 35.0, 60.0]), -1).reshape(-1, 2)
    xy = np.concatenate([row, scattered + rng.uniform(-4.0, 4.0, (20, 2))])
    step = rng.normal(0.0, 1.0, (30, 2))
    step *= 0.3 / np.hypot(*step.T)[:, None]
    step[:10] = [0.3, 0.0]  # the row moves along the rod, with it
    theta = rng.uniform(-np.pi, np.pi, 30) + 0.02 * k * rng.choice([-1.0, 1.0], 30)
    return np.c_[xy + k * step, theta], np.array([[0.3 * k, 0.0, 0.0]])


CAL_06 = Calibration(0.6, offset_um=(-96.0, 96.0))  # 320 px = 192 um field


def test_local_fits_give_the_poses_a_full_detect_gives():
    """Frames between searches (patches around the tracked robots and the rod, the last search's
    flat field) give the same robots as detect() on the same frames, to the fits' own scatter."""
    cam = MicroscopeCamera(CAL_06, (320, 320), seed=4)  # a scene with no unscheduled search
    tracker = Tracker(CAL_06, n_max=40, max_step_um=3.0, search_every=4)
    n_local, diffs, dths = 0, [], []
    for k in range(8):
        robots, rods = _crowd_at_0p6(k)
        frame = cam.render(robots, rods)
        det = tracker.detect(frame)
        tracker.update_detections(det, 0.3 * k)
        if tracker.last_searched:
            assert k % 4 == 0 and tracker.last_fallback is None  # only the scheduled searches
            n_searched = len(det.robots_um)
            assert n_searched >= 29  # one of the row touching the rod may be missed
            continue
        n_local += 1
        full = detect(frame, CAL_06)
        r, c, d = _match(full.robots_um, det.robots_um)
        # the tracked robots are those of the last search (nothing else is looked for in between),
        # every one a true robot; every robot the full detect finds is among them but for at most
        # one of the row touching the rod that the last search missed (the full detect of a frame
        # between searches may miss robots of the packed row that the local fits keep)
        assert len(det.robots_um) == n_searched
        assert len(_match(robots, det.robots_um)[0]) == len(det.robots_um)
        assert len(r) >= len(full.robots_um) - 1
        diffs += list(d)
        dths += list(np.degrees(np.abs(np.angle(np.exp(1j * (full.robots_um[r, 2] - det.robots_um[c, 2]))))))
        assert np.allclose(det.robot_quality[c], full.robot_quality[r], atol=0.25)  # the support's cells differ
        for found in (full, det):  # both against the truth: a frame of 30 with 10 packed, its p95 is
            rt, ct, dt = _match(robots, found.robots_um)  # the 2nd worst robot: 0.35 um, not the 0.3
            assert np.median(dt) < 0.1 and np.percentile(dt, 95) < 0.35
            assert np.hypot(*(found.rods_um[0, :2] - rods[0, :2])) < 0.3  # the rod-centre bound
    assert n_local == 6
    # two fits from different starts (where the robot was, the matched filter's peak) stopped after
    # the same few Gauss-Newton steps agree to a tenth of the position target's median; in the row
    # a search refits the packed robots twice (and may find one more there), the local fit once:
    # they differ by up to the packed robots' own scatter
    assert np.median(diffs) < 0.01 and max(diffs) < 0.4
    assert np.median(dths) < 1.0 and max(dths) < 10.0


def test_tracker_fits_locally_while_a_robot_is_out_across_the_edge():
    """A robot that walks out across the frame's edge is lost there without forcing a search of
    every frame; when it walks back in, the sparse check sees it, the frame is searched and the
    robot is found in its old slot; the others keep theirs throughout."""
    cam = MicroscopeCamera(CAL, SHAPE, seed=13)
    tracker = Tracker(CAL, n_max=6, max_step_um=3.0, search_every=100, keep_frames=8)
    robots = np.array([[-30.0, 20.0, 0.5], [10.0, -25.0, -1.0], [54.0, 5.0, 2.0]])
    xs = [54.0, 56.5, 59.0, 61.5, 64.0, 66.5, 69.0, 66.5, 64.0, 61.5, 59.0, 56.5]  # the edge is at 64 um
    searched, kinds = [], []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", TrackingWarning)
        for k, x in enumerate(xs):
            robots[2, 0] = x
            s = tracker.update(cam.render(robots), 0.3 * k)
            searched.append(tracker.last_searched)
            kinds += [(e.kind, e.slot) for e in s.events]
            r, c, d = _match(robots, s.robots_um[s.present])
            assert len(r) == s.present.sum()  # no false ones
            assert (d[robots[r, 0] < 60.0] < 0.3).all()  # the bound, inside the field
            slots = np.flatnonzero(s.present)[c[np.argsort(r)]]
            if k == 0:
                first = slots
            assert np.array_equal(slots[:2], first[:2])  # the two inside are always seen, in their slots
            if x < 60.0:  # more than a radius inside the field
                assert len(r) == 3 and slots[2] == first[2]  # and the third in its own slot
    lost = [i for i, (kind, slot) in enumerate(kinds) if kind == "lost"]
    assert len(lost) == 1 and kinds[lost[0]][1] == first[2] and ("found", first[2]) in kinds
    assert not any(kind in ("new", "freed") for kind, _ in kinds[3:])
    # out of view (frames 5 to 7) it forces no search; the frames where it shows again are searched
    assert not any(searched[1:8]) and searched[-2] and not searched[-1]


def test_tracker_keeps_robots_that_move_far_between_searches():
    """Robots stepping 2 um (4 px) a frame: a fit from the last position can slide onto the
    robot's outline; the tracker then looks for it around there instead of losing it."""
    cam = MicroscopeCamera(CAL, SHAPE, seed=10)
    start = np.array([[-45.0, 30.0, 0.3], [-40.0, -5.0, 2.0], [-50.0, -30.0, -1.2], [-30.0, 45.0, -2.8]])
    tracker = Tracker(CAL, n_max=6, max_step_um=3.0, search_every=100)
    for k in range(10):
        robots = start + [2.0 * k, 0.5 * k, 0.1 * k]
        s = tracker.update(cam.render(robots), 0.3 * k)
        r, c, d = _match(robots, s.robots_um[s.present])
        assert len(r) == 4 and s.present.sum() == 4 and not any(e.kind == "lost" for e in s.events)
        assert d.max() < 0.3  # the 95th-percentile bound


def _rows_along_a_rod(seed):
    """Three hexagonal rows of robots on both sides of a rod at 0.5 um/px, the first rows touching
    it (0.15 um gaps), headings uniform from the seed: (robots (96, 3), rods (1, 3), first_row (96,))."""
    rng = np.random.default_rng(seed)
    phi = 0.9
    ax, nrm = np.array([np.cos(phi), np.sin(phi)]), np.array([-np.sin(phi), np.cos(phi)])
    pts, first = [], []
    for k in range(3):
        for side in (1, -1):
            off = side * (6.15 + k * 6.15 * np.sqrt(3) / 2)
            for u in np.arange(-48 + (k % 2) * 6.15 / 2, 48, 6.15):
                pts.append(u * ax + off * nrm)
                first.append(k == 0)
    pts = np.array(pts)
    return np.c_[pts, rng.uniform(-np.pi, np.pi, len(pts))], np.array([[0.0, 0.0, phi]]), np.array(first)


def _rows_scene_all_found(seed):
    """The rows-along-a-rod scene of ``seed`` filmed at 0.5 um/px, detected: every robot found,
    none false, within the issue's 95th-percentile position bound."""
    cal = Calibration(0.5, offset_um=(-96.0, 96.0))  # 384 px = 192 um
    robots, rods, first = _rows_along_a_rod(seed)
    frame = MicroscopeCamera(cal, (384, 384), seed=seed).render(robots, rods)
    det = detect(frame, cal)
    r, c, d = _match(robots, det.robots_um)
    assert len(r) == len(robots) and len(det.robots_um) == len(robots)  # all found, none false
    assert np.percentile(d, 95) < 0.3  # the 95th-percentile bound
    return cal, robots, first, frame, det, r, c


@pytest.mark.parametrize("seed", [25, 43])
def test_one_fit_across_two_touching_robots_is_split_in_two(seed, monkeypatch):
    """Scenes (fixed seeds) where one template is fitted across two touching robots and passes
    the tests: the split of poorly correlating crowded fits finds both, with no false one."""
    cal, robots, _, frame, _, _, _ = _rows_scene_all_found(seed)
    from swarm_rl.rigs import tracking
    monkeypatch.setattr(tracking._RobotFinder, "_split_merged", lambda self, fitter, *fits: fits[:4])
    merged = detect(frame, cal)
    assert len(_match(robots, merged.robots_um)[0]) < len(robots)  # without the split: one is missed


@pytest.mark.parametrize("seed", [24, 34, 104])
def test_robots_beside_their_matched_filter_peak_are_found_by_ring_fits(seed, monkeypatch):
    """Scenes (fixed seeds) where touching robots' facing caps put the matched filter's peak a
    radius or more off a robot, so that its own fit does not reach it: the fits seeded around the
    failed peaks find every robot, with no false one, within the issue's orientation bound. (Of
    the scenes of seeds 0-119, 36 lose robots without these fits, 4 with them.)"""
    cal, robots, first, frame, det, r, c = _rows_scene_all_found(seed)
    e = np.degrees(np.abs(np.angle(np.exp(1j * (det.robots_um[c, 2] - robots[r, 2])))))
    assert np.percentile(e, 95) < 15.0  # the orientation bound
    from swarm_rl.rigs import tracking
    none = (np.zeros((0, 2)), np.zeros(0), np.zeros(0), np.zeros(0))
    monkeypatch.setattr(tracking._RobotFinder, "_fit_rings", lambda self, *args: none)
    without = detect(frame, cal)
    assert len(_match(robots, without.robots_um)[0]) < len(robots)  # without them: robots missed


@pytest.mark.parametrize("contiguous", [True, False])
def test_templates_are_placed_as_a_loop_over_the_robots_would(contiguous):
    """Placing many fitted templates at once (overlapping ones accumulate, windows cut at the
    frame's edges) gives what subtracting them one robot at a time does."""
    from swarm_rl.rigs import tracking
    rng = np.random.default_rng(3)
    h, w = 64, 80
    img = rng.normal(size=(h, w)).astype(np.float32)
    if not contiguous:
        img = np.asfortranarray(img)
    fitter = tracking._TemplateFit(img, 6.0, 8)
    c = np.r_[rng.uniform(10, 50, (6, 2)), [[2.3, 30.0], [78.6, 5.2], [40.0, -3.0], [40.0, 63.4]]]
    c[1] = c[0] + [7.0, 2.0]  # overlapping windows
    angle, amp = rng.uniform(-np.pi, np.pi, len(c)), rng.uniform(0.5, 1.5, len(c))
    expected = img.copy()
    p = 2 * fitter.pad + 1
    for i in range(len(c)):  # one robot at a time: its sprite on the whole window, cut at the edges
        ci = np.rint(c[i]).astype(int)
        dx = fitter.u + np.float32(ci[0] - c[i, 0])
        dy = fitter.v + np.float32(ci[1] - c[i, 1])
        ca, sa = np.float32(np.cos(angle[i])), np.float32(np.sin(angle[i]))
        tu, tv = dx * ca + dy * sa + fitter.pad, -dx * sa + dy * ca + fitter.pad
        sprite = cv2.remap(fitter.template, tu, tv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                           borderValue=0.0) * np.float32(amp[i]) * fitter.window
        x0, y0 = ci[0] - fitter.pad, ci[1] - fitter.pad
        ax, ay, bx, by = max(x0, 0), max(y0, 0), min(x0 + p, w), min(y0 + p, h)
        expected[ay:by, ax:bx] -= sprite[ay - y0:by - y0, ax - x0:bx - x0]
    got = img.copy(order="K")
    fitter.subtract(got, c, angle, amp)
    assert got.flags.c_contiguous == contiguous
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-5)
    assert np.abs(got - img).max() > 0.1  # the templates were placed


# ------------------------------------------------------------------------------ defocus
def _apart_scene(rng):
    """The 12 robots of :func:`_scene` with none touching (every one apart from the others), and its rod."""
    g = np.stack(np.meshgrid([-45.0, -20.0, 5.0, 30.0], [50.0, 25.0, 0.0]), -1).reshape(-1, 2)
    xy = g + rng.uniform(-2, 2, g.shape)
    return np.c_[xy, rng.uniform(-np.pi, np.pi, len(xy))], np.array([[0.0, -35.0, 0.15]])


@pytest.mark.parametrize("value", [-0.1, float("nan"), float("inf"), True, "1.0", 51.0])
def test_defocus_setting_is_validated(value):
    with pytest.raises(ValueError, match="defocus_sigma_um"):
        TrackingConfig(defocus_sigma_um=value)


def test_defocused_frames_are_flagged_with_the_setting_to_raise():
    rng = np.random.default_rng(11)
    robots, rods = _apart_scene(rng)
    sharp = MicroscopeCamera(CAL, SHAPE, seed=3).render(robots, rods)  # the camera's focus: 0.6 um
    blurred = MicroscopeCamera(CAL, SHAPE, CameraConfig(defocus_sigma_um=1.0), seed=3).render(robots, rods)
    with warnings.catch_warnings():
        warnings.simplefilter("error", TrackingWarning)  # a frame in focus gets no warning at all
        det = detect(sharp, CAL)
    assert det.blur_um <= 0.6  # the family's sharpest template is one pixel (0.5 um) here
    with pytest.warns(TrackingWarning, match=r"defocus_sigma_um=(0\.9|1\.0|1\.1)"):
        det = detect(blurred, CAL)
    assert abs(det.blur_um - 1.0) < 0.15  # the estimate read 0.91-1.0 um on the benchmark's scenes
    assert len(det.robots_um) < len(robots) // 2  # what the flag is for: the sharp template misses them


def test_packed_robots_in_focus_are_not_flagged_as_defocused():
    """Touching neighbours blur a robot's outline: the focus check reads isolated robots only."""
    cal = Calibration(0.5, offset_um=(-96.0, 96.0))
    for seed in (3, 25):
        robots, rods, _ = _rows_along_a_rod(seed)
        frame = MicroscopeCamera(cal, (384, 384), seed=seed).render(robots, rods)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", TrackingWarning)
            det = detect(frame, cal)
        assert not [w for w in caught if "defocus_sigma_um" in str(w.message)]
        assert not det.blur_um > 0.6  # NaN (no isolated robot) or in focus


def test_a_blur_setting_larger_than_the_frame_shows_is_flagged():
    rng = np.random.default_rng(12)
    robots, rods = _apart_scene(rng)
    sharp = MicroscopeCamera(CAL, SHAPE, seed=4).render(robots, rods)
    with pytest.warns(TrackingWarning, match="sharper"):
        detect(sharp, CAL, TrackingConfig(defocus_sigma_um=1.5))


def test_blurs_under_a_pixel_read_frames_as_the_default():
    rng = np.random.default_rng(13)
    robots, rods = _scene(rng)
    frame = MicroscopeCamera(CAL, SHAPE, seed=5).render(robots, rods)
    a, b = detect(frame, CAL), detect(frame, CAL, TrackingConfig(defocus_sigma_um=0.4))  # 0.8 px
    assert np.array_equal(a.robots_um, b.robots_um) and np.array_equal(a.robot_quality, b.robot_quality)


@pytest.mark.parametrize("sigma_um", [1.0, 1.5])
def test_the_matching_blur_setting_finds_defocused_robots(sigma_um):
    rng = np.random.default_rng(14)
    cam = MicroscopeCamera(CAL, SHAPE, CameraConfig(defocus_sigma_um=sigma_um), seed=6)
    cfg = TrackingConfig(defocus_sigma_um=sigma_um)
    pos = []
    for _ in range(2):
        robots, rods = _apart_scene(rng)
        with warnings.catch_warnings():
            warnings.simplefilter("error", TrackingWarning)  # matched: no defocus (or other) warning
            det = detect(cam.render(robots, rods), CAL, cfg)
        r, c, d = _match(robots, det.robots_um)
        assert len(r) == len(robots) and len(det.robots_um) == len(robots)  # recall 1, no false ones
        e = np.degrees(np.abs(np.angle(np.exp(1j * (det.robots_um[c, 2] - robots[r, 2])))))
        assert e.max() < 15.0  # the heading p95 bound
        assert len(det.rods_um) == 1 and np.hypot(*(det.rods_um[0, :2] - rods[0, :2])) < 0.3  # rod-centre bound
        pos += list(d)
    assert np.median(pos) < 0.1 and np.max(pos) < 0.3  # the position bounds (median, p95)


def test_tracker_follows_defocused_robots_between_searches():
    rng = np.random.default_rng(15)
    robots, rods = _apart_scene(rng)
    cam = MicroscopeCamera(CAL, SHAPE, CameraConfig(defocus_sigma_um=1.0), seed=7)
    tracker = Tracker(CAL, n_max=16, max_step_um=2.0, config=TrackingConfig(defocus_sigma_um=1.0))
    local = 0
    for k in range(6):
        moved = robots.copy()
        moved[:, :2] += 0.4 * k * np.c_[np.cos(robots[:, 2]), np.sin(robots[:, 2])]
        state = tracker.update(cam.render(moved, rods), float(k))
        local += tracker.last_searched is False
        slots = np.flatnonzero(state.present)
        assert len(slots) == len(robots)
        r, c, d = _match(moved, state.robots_um[slots])
        assert len(r) == len(robots) and d.max() < 0.3  # the position p95 bound
    assert local >= 3  # most frames between searches were fitted locally, not searched


@pytest.mark.parametrize("seed", [0, 4])
def test_blurred_crowds_are_searched_around_the_robots_found(seed, monkeypatch):
    """Packed rows at 0.8 um of blur (fixed seeds): the fits seeded around the robots found find
    the ones the matched filter misses between them, with no false one."""
    cal = Calibration(0.5, offset_um=(-96.0, 96.0))
    robots, rods, _ = _rows_along_a_rod(seed)
    frame = MicroscopeCamera(cal, (384, 384), CameraConfig(defocus_sigma_um=0.8), seed=seed).render(robots, rods)
    cfg = TrackingConfig(defocus_sigma_um=0.8)
    det = detect(frame, cal, cfg)
    r, c, d = _match(robots, det.robots_um)
    assert len(r) == len(robots) and len(det.robots_um) == len(robots)  # all found, none false
    assert np.percentile(d, 95) < 0.75  # blurred packed robots: 0.56-0.70 um measured, not the in-focus bound
    assert len(det.rods_um) == 1
    from swarm_rl.rigs import tracking
    monkeypatch.setattr(tracking._RobotFinder, "crowd_fits", lambda self, found, off: (np.zeros((0, 3)), np.zeros(0)))
    assert len(_match(robots, detect(frame, cal, cfg).robots_um)[0]) < len(robots)  # without them: missed
