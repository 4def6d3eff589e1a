"""Tracking loss and relocalisation against the keyframe store, checked against ground truth.

A camera orbits the furniture of the ray-cast box room, the depth goes black for 15 frames
while the camera jumps back (~1 m, ~48 deg) to a place it saw before; tracking must resume
from a stored keyframe within 10 frames, fuse nothing with a wrong pose, and track within 2 cm.
"""

from __future__ import annotations

import numpy as np
import pytest
from slam_scene import ROOM, SMALL, look_pose, make_scene, render

from inseg_log.algorithms.slam import DenseSlam, SlamConfig
from inseg_log.algorithms.slam_keyframes import (
    CODE_H,
    CODE_W,
    KeyframeStore,
    code_dissimilarity,
    frame_code,
    pose_distance,
)
from inseg_log.algorithms.trajectory_metrics import ate_rmse

CFG = SlamConfig(voxel_size=0.02, block_count=4000, render_stride=1)
BLACKOUT = 15
BEFORE, RESUME_AT, AFTER = 48, 8, 20  # frames before the blackout, where it resumes, how many


def orbit(i: int, n: int = BEFORE) -> np.ndarray:
    """Pose i of an arc (radius 1.2 m, 1 rad over n frames) around the furniture."""
    target = np.array([0.0, 0.5, 1.5])
    theta = -0.5 + i / (n - 1)
    eye = target + 1.2 * np.array([np.sin(theta), -0.3, -np.cos(theta)])
    return look_pose(eye, target)


@pytest.fixture(scope="module")
def blackout_run():
    """(gt poses, results, index of the first frame after the blackout) of one run."""
    scene = make_scene(ROOM)
    frames = []
    for i in range(BEFORE):
        frames.append((*render(scene, orbit(i))[:2], orbit(i)))
    c, d, _ = frames[-1]
    for _ in range(BLACKOUT):  # camera covered: zero depth, it moves meanwhile
        frames.append((c, np.zeros_like(d), None))
    for i in range(RESUME_AT, RESUME_AT + AFTER):
        frames.append((*render(scene, orbit(i))[:2], orbit(i)))
    gt = [orbit(i) for i in range(BEFORE)] + [None] * BLACKOUT
    gt += [orbit(i) for i in range(RESUME_AT, RESUME_AT + AFTER)]
    return frames, gt


def run(config: SlamConfig, frames):
    slam = DenseSlam(config)
    out = [slam.step(c, d, SMALL, p if n == 0 else None) for n, (c, d, p) in enumerate(frames)]
    return slam, out


def test_jump_is_large():
    t, r = pose_distance(orbit(BEFORE - 1), orbit(RESUME_AT))
    assert t >= 0.5 and r >= 30


def test_relocalises_after_blackout_and_jump(blackout_run):
    frames, gt = blackout_run
    slam, results = run(CFG, frames)
    first_after = BEFORE + BLACKOUT
    before, dark, after = (
        results[:BEFORE], results[BEFORE:first_after], results[first_after:]
    )  # fmt: skip
    assert all(r.tracking_ok for r in before[1:])
    assert {r.state for r in dark[CFG.lost_after :]} == {"lost"}
    assert len({r.map_size for r in dark}) == 1  # nothing fused, map kept
    # Tracking resumes (fused, state tracking) within 10 frames after the blackout ...
    resumed = next(i for i, r in enumerate(after) if r.tracking_ok)
    assert resumed < 10
    reloc = [r for r in after[:resumed] if r.state == "relocalised"]
    assert reloc and reloc[0].keyframe >= 0  # ... from a stored keyframe
    assert all(r.state == "tracking" and r.tracking_ok for r in after[resumed:])
    # ... and the frames from the relocalisation on are within 2 cm of ground truth.
    first = next(i for i, r in enumerate(after) if r.state == "relocalised")
    est = np.array([r.pose for r in after[first:]])
    ref = np.array(gt[first_after + first :])
    assert ate_rmse(est, ref, align=False) <= 0.02
    # No frame is fused with a wrong pose.
    for r, g in zip(results, gt, strict=True):
        if r.tracking_ok:
            t, rot = pose_distance(r.pose, g)
            assert t < 0.03 and rot < 2.0
    assert 1 < len(slam.keyframes) <= CFG.max_keyframes


def test_without_relocalisation_tracking_does_not_come_back(blackout_run):
    frames, gt = blackout_run
    _, results = run(CFG.model_copy(update={"relocalisation": False}), frames)
    after = results[BEFORE + BLACKOUT :]
    errors = [pose_distance(r.pose, g)[0] for r, g in zip(after, gt[-AFTER:], strict=True)]
    assert min(errors) > 0.1  # the old pose is kept: the relocalisation did the work above
    assert all(r.state == "tracking" for r in results)


def test_snapshot_while_lost_restores_bit_for_bit(blackout_run):
    frames, _ = blackout_run
    cut = BEFORE + 5  # lost, keyframes stored
    full = DenseSlam(CFG)
    for n, (c, d, p) in enumerate(frames[:cut]):
        full.step(c, d, SMALL, p if n == 0 else None)
    state = full.snapshot()
    assert all(isinstance(v, np.ndarray) for v in state.values())
    assert state["keyframes/codes"].dtype == np.int8
    resumed = DenseSlam(CFG)
    resumed.restore(state)
    rest = frames[cut:]
    for (c, d, _), in zip(rest[:14], strict=False):
        a, b = full.step(c, d, SMALL), resumed.step(c, d, SMALL)
        np.testing.assert_array_equal(a.pose, b.pose)
        assert (a.state, a.keyframe, a.tracking_ok) == (b.state, b.keyframe, b.tracking_ok)
    sa, sb = full.snapshot(), resumed.snapshot()
    assert sa.keys() == sb.keys()
    for k in sa:
        np.testing.assert_array_equal(sa[k], sb[k], err_msg=k)


def test_keyframe_store_is_compact_and_bounded(blackout_run):
    frames, _ = blackout_run
    slam, _ = run(CFG.model_copy(update={"max_keyframes": 3}), frames[:BEFORE])
    assert len(slam.keyframes) == 3
    per_frame = frames[0][1].nbytes + frames[0][0].nbytes
    assert slam.keyframes.nbytes == 3 * (2 * CODE_W * CODE_H + 16 * 8 + 8)
    assert slam.keyframes.nbytes < per_frame / 10  # codes, not frames


def test_code_lookup_finds_the_same_view():
    scene = make_scene(ROOM)
    store = KeyframeStore(10, 0.1, 10.0)
    for i in range(0, BEFORE, 8):
        c, d, _ = render(scene, orbit(i))
        store.add(frame_code(c, d), orbit(i), i)
    c, d, _ = render(scene, orbit(17))
    ids, dist = store.nearest(frame_code(c, d), 2)
    assert set(store.frames[ids]) == {16, 24}  # the two nearest views along the arc
    assert dist[0] < dist[1] or store.frames[ids[0]] == 16
    assert code_dissimilarity(frame_code(c, d), frame_code(c, d)[None])[0] == 0.0
    empty = frame_code(c, np.zeros_like(d))
    assert np.isinf(code_dissimilarity(empty, empty[None])[0])


@pytest.mark.slow
def test_synthetic_room_blackout_and_jump():
    """The same on a synthetic room (training seed, 320x240, sensor noise): camera at frame 69
    goes dark for 15 frames and comes back at frame 20 (0.55 m, 59 deg away)."""
    from inseg_log.sources.synthetic import SyntheticConfig, SyntheticSource

    src = SyntheticSource(SyntheticConfig(seed=1003, frames=100))
    order = list(range(70)) + [None] * BLACKOUT + list(range(20, 45))
    t, rot = pose_distance(src.pose(69), src.pose(20))
    assert t >= 0.5 and rot >= 30
    slam, last, results, gt = DenseSlam(SlamConfig()), 0, [], []
    for n, i in enumerate(order):
        f = src.frame(last if i is None else i)
        depth = np.zeros_like(f.depth) if i is None else f.depth
        last = last if i is None else i
        results.append(slam.step(f.color, depth, f.intrinsics, f.gt_pose if n == 0 else None))
        gt.append(src.pose(last))
    after = results[70 + BLACKOUT :]
    resumed = next(i for i, r in enumerate(after) if r.tracking_ok)
    assert resumed < 10 and any(r.state == "relocalised" for r in after[:resumed])
    first = next(i for i, r in enumerate(after) if r.state == "relocalised")
    est = np.array([r.pose for r in after[first:]])
    assert ate_rmse(est, np.array(gt[70 + BLACKOUT + first :]), align=False) <= 0.02
    for r, g in zip(results, gt, strict=True):
        if r.tracking_ok:
            t, rot = pose_distance(r.pose, g)
            assert t < 0.03 and rot < 2.0


def test_snapshot_without_keyframe_store_restores(blackout_run):
    """Snapshots recorded before the keyframe store existed still restore (empty store)."""
    frames, _ = blackout_run
    slam = DenseSlam(CFG)
    for n, (c, d, p) in enumerate(frames[:4]):
        slam.step(c, d, SMALL, p if n == 0 else None)
    old = {k: v for k, v in slam.snapshot().items()
           if not k.startswith("keyframes/") and k not in ("state", "fails")}  # fmt: skip
    resumed = DenseSlam(CFG)
    resumed.restore(old)
    assert len(resumed.keyframes) == 0
    a, b = slam.step(*frames[4][:2], SMALL), resumed.step(*frames[4][:2], SMALL)
    np.testing.assert_array_equal(a.pose, b.pose)


def test_real_kinect_frames_blackout_and_return(real_data):
    """The same on real Kinect frames (the 7-Scenes sample): 100 frames tracked, the camera
    covered for 15 (colour and depth zero), then back at frame 0's view (~52 cm, ~17 deg from
    where it was). Re-localised within 10 frames, every frame fused after it within 2 cm of the
    ground truth, none fused with a wrong pose."""
    from inseg_log.replayer.benchmark import load_frames

    frames = list(load_frames(f"7scenes:{real_data}", 320, 240, 100))
    seq = [(f.color, f.depth) for f in frames]
    seq += [(np.zeros_like(frames[0].color), np.zeros_like(frames[0].depth))] * BLACKOUT
    back = frames[:AFTER]  # the camera is back where the recording started
    seq += [(f.color, f.depth) for f in back]
    jump = frames[-1].gt_pose, back[0].gt_pose
    assert np.linalg.norm(jump[0][:3, 3] - jump[1][:3, 3]) > 0.5
    slam = DenseSlam(SlamConfig())
    results = [
        slam.step(c, d, frames[0].intrinsics, frames[0].gt_pose if n == 0 else None)
        for n, (c, d) in enumerate(seq)
    ]
    after = results[len(frames) + BLACKOUT :]
    assert all(not r.tracking_ok for r in results[len(frames) : len(frames) + BLACKOUT])
    fused = [n for n, r in enumerate(after) if r.tracking_ok]
    assert fused and fused[0] <= 10, [r.state for r in after]
    assert after[0].state == "relocalised"
    errors = [np.linalg.norm(after[n].pose[:3, 3] - back[n].gt_pose[:3, 3]) for n in fused]
    assert max(errors) < 0.02, np.round(errors, 4)
    assert ate_rmse(np.array([after[n].pose for n in fused]),
                    np.array([back[n].gt_pose for n in fused])) < 0.02  # fmt: skip


def _far(i: int, radius: float = 1.9) -> np.ndarray:
    """Pose i of the arc of ``orbit`` but farther out: ~0.7 m from every keyframe."""
    target = np.array([0.0, 0.5, 1.5])
    theta = -0.5 + i / (BEFORE - 1)
    return look_pose(target + radius * np.array([np.sin(theta), -0.3, -np.cos(theta)]), target)


def test_global_registration_fuses_no_wrong_pose_in_a_box_room(monkeypatch):
    """``reloc_global`` on, the camera back far from every keyframe in a room of boxes, whose
    planes FPFH cannot tell apart: its wrong guesses are refused, what it accepts is right, and
    nothing is fused wrongly."""
    import inseg_log.algorithms.slam as slam_module

    attempts: list[tuple[np.ndarray | None, object]] = []
    accepted: list[tuple[int, tuple]] = []  # (frame, what _relocalise_globally returned)
    register, accept = slam_module.register, DenseSlam._relocalise_globally

    def spy_register(*args, **kwargs):
        guess = register(*args, **kwargs)
        attempts.append((None if guess is None else guess[0], None))
        return guess

    def spy_accept(self, *args):
        found = accept(self, *args)
        if attempts:
            attempts[-1] = (attempts[-1][0], found)
        if found is not None:
            accepted.append((self._frames, found))  # frames before this one = its index
        return found

    monkeypatch.setattr(slam_module, "register", spy_register)
    monkeypatch.setattr(DenseSlam, "_relocalise_globally", spy_accept)
    scene = make_scene(ROOM)
    frames = [(*render(scene, orbit(i))[:2], orbit(i)) for i in range(BEFORE)]
    c, d, _ = frames[-1]
    frames += [(c, np.zeros_like(d), None)] * BLACKOUT
    poses = [_far(i) for i in range(24, 36)]
    frames += [(*render(scene, p)[:2], p) for p in poses]
    gt = [orbit(i) for i in range(BEFORE)] + [None] * BLACKOUT + poses
    config = CFG.model_copy(update={"reloc_global": True, "reloc_global_every": 1})
    _, results = run(config, frames)
    keyframe_poses = [orbit(i) for i in range(BEFORE)]
    assert min(pose_distance(p, q)[0] for p in poses for q in keyframe_poses) > 0.5
    for r, g in zip(results, gt, strict=True):
        if r.tracking_ok:
            t, rot = pose_distance(r.pose, g)
            assert t < 0.03 and rot < 2.0, (r.state, r.reason, t, rot)
    guesses = [(guess, found) for guess, found in attempts if guess is not None]
    assert guesses  # the registration ran and proposed poses ...
    wrong = [found for g, found in guesses if min(pose_distance(g, p)[0] for p in poses) > 0.3]
    assert wrong and all(found is None for found in wrong)  # ... wrong ones, all refused
    for frame, found in accepted:  # right ones may be accepted, and then are right
        t, rot = pose_distance(found[0], gt[frame])
        assert t < 0.03 and rot < 2.0


def test_real_kinect_frames_carried_into_a_half_mapped_view(real_data):
    """The camera covered after frame 79 of the 7-Scenes sample and uncovered at frame 120
    (27 cm, 14 deg on, into a view half of which was never mapped; no keyframe within 30 cm).
    The keyframes cannot bring tracking back; with ``reloc_global`` the whole-map registration
    does, within 10 frames, and every frame fused after it is within 2 cm of where the
    uninterrupted run puts it against the ground truth. A snapshot taken while lost restores
    and continues bit for bit."""
    from inseg_log.replayer.benchmark import load_frames

    frames = list(load_frames(f"7scenes:{real_data}", 320, 240, 135))
    k, first = frames[0].intrinsics, frames[0].gt_pose
    dark = (np.zeros_like(frames[0].color), np.zeros_like(frames[0].depth))
    head = [(f.color, f.depth) for f in frames[:80]] + [dark] * BLACKOUT
    tail = frames[120:]

    def steps(slam, seq, start=0):
        return [slam.step(c, d, k, first if start + n == 0 else None)
                for n, (c, d) in enumerate(seq)]  # fmt: skip

    reference = steps(DenseSlam(SlamConfig()), [(f.color, f.depth) for f in frames])
    plain = DenseSlam(SlamConfig())
    steps(plain, head)
    assert all(not r.tracking_ok for r in steps(plain, [(f.color, f.depth) for f in tail[:8]]))

    slam = DenseSlam(SlamConfig(reloc_global=True))
    steps(slam, head)
    state = slam.snapshot()
    after = steps(slam, [(f.color, f.depth) for f in tail], start=len(head))
    fused = [n for n, r in enumerate(after) if r.tracking_ok]
    assert fused and fused[0] <= 10, [r.state for r in after]
    assert any(r.reason == "relocalised (global registration)" for r in after[: fused[0]])
    for n in fused:
        truth = tail[n].gt_pose[:3, 3]
        ours = np.linalg.norm(after[n].pose[:3, 3] - truth)
        uninterrupted = np.linalg.norm(reference[120 + n].pose[:3, 3] - truth)
        assert ours < uninterrupted + 0.02, (n, ours, uninterrupted)

    restored = DenseSlam(SlamConfig(reloc_global=True))
    restored.restore(state)
    again = steps(restored, [(f.color, f.depth) for f in tail], start=len(head))
    for a, b in zip(after, again, strict=True):
        assert a.state == b.state and np.array_equal(a.pose, b.pose)
