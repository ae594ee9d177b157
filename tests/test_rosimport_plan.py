"""The episode plan of `mmds import` on hand-built pass-one topics: frame clock, segments and gaps,
spans, holds, interpolation, event windows, the frame cap. No bag is read (pure array functions).

Every array handed to the plan is read-only, so these tests also show the plan never writes into
what pass one froze."""

import dataclasses

import numpy as np
import pytest

from mmds.errors import MmdsError, MmdsRuntimeError
from mmds.rosimport import plan
from mmds.rosimport.mapping import TopicMap
from mmds.rosimport.topics import EventRows, ImageMeta, LowdimRows, TopicData, frozen
from mmds.sensors.events import EVENT_DTYPE

S = 1_000_000_000  # ns per second
P10 = S // 10  # ns per frame at 10 fps


def _ns(values) -> np.ndarray:
    return frozen(np.asarray(values, np.int64))


def image(times, topic="/cam/image_raw", stream="images.cam", recv=None) -> TopicData:
    t = _ns(times)
    return TopicData(TopicMap(topic, stream, "sensor_msgs/msg/Image"), t, t if recv is None else _ns(recv),
                     image=ImageMeta("rgb", (4, 6, 3)))


def lowdim(times, values, topic="/joint_states", stream="state", align="interpolate") -> TopicData:
    t = _ns(times)
    vals = frozen(np.asarray(values, np.float64).reshape(len(t), -1))
    names = tuple(f"v{i}" for i in range(vals.shape[1]))
    return TopicData(TopicMap(topic, stream, "sensor_msgs/msg/JointState", align), t, t,
                     lowdim=LowdimRows(names, vals))


def events(t_ns, topic="/dvs/events", stream="events.dvs") -> TopicData:
    ev = np.zeros(len(t_ns), EVENT_DTYPE)
    ev["t_ns"] = t_ns
    ev["x"] = np.arange(len(t_ns)) % 6
    t = _ns(t_ns)
    recv = _ns([t_ns[0]] if len(t_ns) else [])  # one message carried them all
    return TopicData(TopicMap(topic, stream, "event_camera_msgs/msg/EventPacket"), recv, recv,
                     events=EventRows(frozen(ev), t, (4, 6), 0))


def topics(*data: TopicData) -> dict[str, TopicData]:
    return {d.map.topic: d for d in data}


# ---- the frame clock -------------------------------------------------------------------------
def test_default_fps_is_the_first_image_topics_median_receive_rate():
    slow = image([0], topic="/a/image_raw")  # one message: no rate, the next topic gives it
    cam = image([0, 1, 2, 3], recv=[0, P10, 2 * P10, 7 * P10 // 2], topic="/b/image_raw")  # receive, not header
    assert plan.default_fps([topics(slow, cam)], None, 1000.0) == 10.0  # the median of 100, 100 and 150 ms
    k30 = [k * 33_333_333 for k in range(5)]
    assert plan.default_fps([{}, topics(image(k30))], None, 1000.0) == 30.0  # rounded to 0.001 Hz
    assert plan.default_fps([topics(cam)], {"fps": 15}, 1000.0) == 15.0  # an mmds MCAP's own


@pytest.mark.parametrize(("own", "recv", "error", "match"), [
    ({"fps": "fast"}, [0, P10], MmdsRuntimeError, r"record gives fps 'fast', not a frame rate in \(0, 1000\]"),
    ({"fps": 5000}, [0, P10], MmdsRuntimeError, "gives fps 5000"),
    (None, [0, 1, 2], MmdsRuntimeError, r"arrive 1 ns apart \(median\), 1e\+09 frames/s, above the cap of 1000"),
    (None, [7, 7, 7], MmdsRuntimeError, "infinitely many frames/s"),
])
def test_default_fps_refuses_corrupt_clocks(own, recv, error, match):
    with pytest.raises(error, match=match):
        plan.default_fps([topics(image(recv))], own, 1000.0)


def test_default_fps_without_images_asks_for_fps():
    with pytest.raises(MmdsError, match="give --fps"):
        plan.default_fps([topics(lowdim([0, P10], [0, 1]))], None, 1000.0)


# ---- segments and spans ----------------------------------------------------------------------
def test_segments_split_at_gaps_of_every_stream_at_once():
    a = _ns([0, 1, 2, 10, 11])  # s: a gap from 2 to 10
    b = _ns([4, 5, 6])  # fills part of it: 2 -> 4 and 6 -> 10 are still gaps of 2 and 4 s
    assert plan.segments([a * S, b * S], "bag", 1.0) == [(0, 11 * S)]
    assert plan.segments([a * S, b * S], "gap", 1.0) == [(0, 2 * S), (4 * S, 6 * S), (10 * S, 11 * S)]
    assert plan.segments([a * S, b * S], "gap", 3.0) == [(0, 6 * S), (10 * S, 11 * S)]  # 2 s gap is no cut
    assert plan.segments([a * S, _ns([])], "gap", 5.0) == [(0, 2 * S), (10 * S, 11 * S)]  # empty streams ignored
    assert plan.segments([_ns([]), _ns([])], "bag", 1.0) == []


def test_episode_span_is_where_every_continuous_stream_has_data():
    img, state = _ns([0, 10, 20, 30]), _ns([25, 5, 15])  # any order
    assert plan.episode_span([img, state], [], (0, 30)) == (5, 25)
    assert plan.episode_span([img, state], [], (12, 30)) == (20, 25)  # inside the segment only
    assert plan.episode_span([img, _ns([40, 50])], [], (0, 50)) is None  # do not overlap
    assert plan.episode_span([img, _ns([])], [], (0, 30)) is None  # a stream with no sample there
    assert plan.episode_span([img], [], (10, 10)) == (10, 10)  # a single instant


def test_episode_span_of_events_alone_runs_from_first_to_last_event_in_the_segment():
    t = _ns([3, 8, 15, 40])
    assert plan.episode_span([], [t], (3, 15)) == (3, 15)  # both ends of the segment included
    assert plan.episode_span([], [t, _ns([1, 20])], (0, 30)) == (1, 20)
    assert plan.episode_span([], [t], (16, 30)) is None


def test_event_slice_and_windows_take_after_lt_t_le_upto():
    t = _ns([900, 901, 1000, 1100, 1101])
    assert plan.event_slice(t, 900, 1100) == (1, 4)
    assert plan.event_slice(t, 2000, 3000) == (5, 5)
    # frames every 100 ns (1e7 fps): the windows are (1000 - 100, 1100]
    assert plan.event_windows(t, _ns([1000, 1100]), 1e7) == (1, 4)


def test_covered_counts_overlapping_ranges_once():
    assert plan.covered([]) == 0
    assert plan.covered([(0, 5), (3, 8), (10, 12), (11, 11)]) == 10
    assert plan.covered([(4, 6), (0, 10)]) == 10


# ---- per-frame samples -------------------------------------------------------------------------
def test_image_hold_gives_bag_order_indices_and_ages():
    idx, age, used = plan.image_hold(_ns([200, 0, 100]), _ns([0, 100, 200, 300]), tol_ns=0)
    assert idx.tolist() == [1, 2, 0, 0] and age.tolist() == [0, 0, 0, 100] and used == 3
    idx, age, _ = plan.image_hold(_ns([0, 101]), _ns([0, 100]), tol_ns=1)  # 1 ns late: within tolerance
    assert idx.tolist() == [0, 1] and age.tolist() == [0, 0]


def test_lowdim_hold_and_interpolate():
    times, values, frames = _ns([100, 0, 200]), frozen(np.array([[1.0], [0.0], [2.0]])), _ns([0, 50, 100, 250])
    vals, err, used = plan.lowdim_values(times, values, frames, 0, "interpolate")
    np.testing.assert_allclose(vals[:, 0], [0.0, 0.5, 1.0, 2.0])  # the end value holds after the last sample
    assert err.tolist() == [0, 50, 0, 50] and used == 3
    vals, err, used = plan.lowdim_values(times, values, frames, 0, "hold")
    assert vals[:, 0].tolist() == [0.0, 0.0, 1.0, 2.0] and err.tolist() == [0, 50, 0, 50] and used == 3


# ---- episodes ----------------------------------------------------------------------------------
def test_a_single_frame_episode():
    t = [5 * P10]
    (ep,) = plan.plan_group(0, topics(image(t), lowdim(t, [3.0])), 10.0)
    assert ep.frame_t.tolist() == t and ep.holds["/cam/image_raw"].tolist() == [0]
    assert ep.lowdim["state"].tolist() == [[3.0]] and ep.usage["/joint_states"].used == 1


def test_a_gap_splits_the_group_into_episodes_or_is_held_across():
    burst = [k * P10 for k in range(11)]  # 0 .. 1 s at 10 Hz, then again 3 .. 4 s
    cam = image(burst + [3 * S + b for b in burst])
    one, two = plan.plan_group(0, topics(cam), 10.0, "gap", 1.0, "bag.mcap")
    assert (one.frame_t[0], one.frame_t[-1], len(one.frame_t)) == (0, S, 11)
    assert (two.frame_t[0], len(two.frame_t)) == (3 * S, 11)
    assert two.holds[cam.map.topic].tolist() == list(range(11, 22))  # message indices in bag order
    assert two.bag == "bag.mcap" and two.group == 0
    (whole,) = plan.plan_group(0, topics(cam), 10.0, "bag")
    held = whole.holds[cam.map.topic]
    assert len(whole.frame_t) == 41 and held[11:30].tolist() == [10] * 19  # the last image holds through the gap
    assert whole.usage[cam.map.topic].used == 22 and whole.usage[cam.map.topic].errors_ns.max() == 2 * S - P10


def test_streams_that_never_overlap_give_no_episode():
    cam, state = image([0, P10, 2 * P10]), lowdim([5 * P10, 6 * P10], [0, 1])
    assert plan.plan_group(0, topics(cam, state), 10.0, "bag") == []
    assert plan.plan_group(0, topics(cam, state), 10.0, "gap", 0.1) == []


def test_topics_of_one_stream_are_concatenated_in_map_order():
    t = [0, P10, 2 * P10]
    a = lowdim(t, [1, 2, 3], topic="/joint_states")
    b = lowdim(t, [[10, 20], [11, 21], [12, 22]], topic="/imu")
    (ep,) = plan.plan_group(0, topics(a, b), 10.0)
    assert ep.lowdim["state"].tolist() == [[1, 10, 20], [2, 11, 21], [3, 12, 22]]


def test_events_alone_get_frames_covering_every_event_as_a_view():
    ev = events([0, 150_000_000, 420_000_000])
    (ep,) = plan.plan_group(0, topics(ev), 10.0)
    assert ep.frame_t.tolist() == [k * P10 for k in range(6)]  # one more frame so that t_{K-1} >= the last event
    assert len(ep.events["dvs"]) == 3 and np.shares_memory(ep.events["dvs"], ev.events.events)
    use = ep.usage[ev.map.topic]
    assert (use.events, use.span, use.used, len(use.errors_ns)) == (3, (0, 3), 0, 0)


def test_events_beside_images_keep_only_the_frames_windows():
    cam = image([P10, 2 * P10, 3 * P10])
    ev = events([0, P10 // 2, P10 + 1, 3 * P10, 3 * P10 + 1])
    (ep,) = plan.plan_group(0, topics(cam, ev), 10.0)
    assert ep.frame_t.tolist() == [P10, 2 * P10, 3 * P10]  # the images' span: events do not widen it
    assert ep.events["dvs"]["t_ns"].tolist() == [P10 // 2, P10 + 1, 3 * P10]  # windows (0, 300 ms]
    assert ep.usage[ev.map.topic].span == (1, 4)


def test_an_episode_over_the_frame_cap_is_refused_before_frames_are_laid_out():
    cam = image([0, P10, 3600 * S])  # a wild stamp an hour later
    with pytest.raises(MmdsRuntimeError, match=r"^x.bag: an episode of 36,001 frames \(3,600 s at 10 fps, header "
                                               r"time\), more than the cap of 1,000; topic /cam/image_raw jumps "
                                               r"3,600 s, from 1970-01-01 00:00:00 to 1970-01-01 01:00:00"):
        plan.plan_group(0, topics(cam), 10.0, bag="x.bag", max_frames=1000)
    assert len(plan.plan_group(0, topics(cam), 10.0, max_frames=36_001)[0].frame_t) == 36_001


def test_the_plan_and_the_topics_are_frozen():
    cam = image([0, P10])
    (ep,) = plan.plan_group(0, topics(cam), 10.0)
    with pytest.raises(dataclasses.FrozenInstanceError):
        ep.frame_t = None
    with pytest.raises(dataclasses.FrozenInstanceError):
        cam.times = None
    with pytest.raises(ValueError, match="read-only"):  # numpy's own error for a read-only array
        cam.times[0] = 1
