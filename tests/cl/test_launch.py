"""clvox.cl.launch: one launcher per queue, typed scalars, pooled buffers, stage timings."""
import numpy as np
import pyopencl as cl

from clvox.cl import Launcher, StageTimes, launcher


def test_one_launcher_per_queue(runtime):
    lz = launcher(runtime)
    assert launcher(runtime.queue) is lz and launcher(runtime.device) is lz
    foreign = cl.CommandQueue(runtime.context, runtime.device, properties=cl.command_queue_properties.PROFILING_ENABLE)
    other = launcher(foreign)
    assert other is not lz and other.queue is foreign and other.pool is lz.pool  # one pool per context


def test_launch_sets_scalar_types_once_and_times_the_stage(runtime):
    lz = launcher(runtime)
    keys = lz.upload(np.arange(1000, dtype=np.float32)[::-1].copy())
    out = lz.empty(1000, np.uint32)
    times = StageTimes()
    with lz.stage(times, "keys"):
        lz.launch("sorting/slice_order", "slice_distance_keys", 1000 // 3, 64, keys.data, np.uint32(1000 // 3),
                  np.float32(0), np.float32(0), np.float32(0), out.data)
    k = lz.kernel("sorting/slice_order", "slice_distance_keys")
    assert id(k) in Launcher._typed
    with lz.stage(times, "keys"):
        lz.launch("sorting/slice_order", "slice_distance_keys", 1000 // 3, 64, keys.data, np.uint32(1000 // 3),
                  np.float32(1), np.float32(0), np.float32(0), out.data)
    seconds = times.seconds()
    assert set(seconds) == {"keys"} and seconds["keys"] > 0
    assert len(times.entries) == 2 and all(len(events) == 1 for _, events in times.entries)


def test_nested_stages_record_in_both_and_reads_come_back(runtime):
    lz = launcher(runtime)
    outer, inner = StageTimes(), StageTimes()
    buf = lz.buffer(64)
    with lz.stage(outer, "all"):
        lz.fill(buf, np.uint32(7), 64)
        with lz.stage(inner, "read"):
            got = lz.read(buf, np.uint32, 16)
    assert (got == 7).all()
    assert len(outer.entries[0][1]) == 2 and len(inner.entries[0][1]) == 1
    assert StageTimes().seconds() == {}
    # an outer stage holding just what the inner one holds (equal lists) closes after it
    with lz.stage(outer, "same"):
        with lz.stage(inner, "same"):
            lz.fill(buf, np.uint32(1), 64)
        lz.fill(buf, np.uint32(2), 64)
    assert len(outer.entries[1][1]) == 2 and len(inner.entries[1][1]) == 1 and not lz._active
