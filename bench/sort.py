"""Key-value sort throughput: clvox's radix and bitonic sorts against their peers, one run per machine.

    python bench/sort.py [--device SPEC] [--quick | --sizes 65536 1048576 ...] [--repeat 5]

Keys: uniform random float32 in [0, 1) (like the preview's squared distances, all four radix
passes needed); values: uint32 slice ids 0..N-1, carried along. Throughput = N / best time,
in Mkeys/s (key+value pairs), for N = 2^16 ... 2^24 (and 35.2M, the paper's largest model, on a
GPU). Device methods are timed on device-resident inputs up to the queue's (or stream's) end;
host methods on numpy arrays. Methods:
  clvox-radix, clvox-bitonic     clvox.sort on pyopencl arrays
  clvox-radix-numpy              clvox.sorting.radix_sort on numpy arrays (upload + sort + download)
  pyopencl-radix                 pyopencl.algorithm.RadixSort (its default 2 bits per pass, the fastest
                                 of 2/4/8 on PoCL here; a memory pool like ours)
  pyopencl-bitonic               pyopencl.bitonic_sort.BitonicSort (powers of two only)
  numpy-argsort, numpy-stable    np.argsort (default / kind="stable") plus a gather of keys and values
  numpy-packed                   (order-preserving key << 32 | value) as uint64, np.sort, unpacked
  torch-sort, cupy-argsort       on a CUDA GPU when importable: stable sort + gather (CUB radix sort)
Every row records the correctness of that same run against numpy's stable argsort: sorted keys
bit-equal, (key, value) pairs kept together, and whether the order of equal keys is the stable one.
A method whose single run exceeds --max-seconds is not run at larger N. Results go to
bench/results/sort-<device>.json and a log-log plot (Mkeys/s vs N) to the .png beside it.
"""
from __future__ import annotations

import gc
import time

import numpy as np

from _common import RESULTS, device_tag, parser, write_results

import clvox
from clvox.cl import get_runtime

PAPER_LARGEST = 35_200_000


def order_key(keys: np.ndarray) -> np.ndarray:
    """float32 -> uint32 in the same order (positive: sign bit set; negative: all bits flipped)."""
    b = keys.view(np.uint32)
    return b ^ (np.uint32(0) - (b >> np.uint32(31)) | np.uint32(0x80000000))


def order_key_inverse(u: np.ndarray) -> np.ndarray:
    return (u ^ (((u >> np.uint32(31)) - np.uint32(1)) | np.uint32(0x80000000))).view(np.float32)


class Method:
    """A sort to time: ``prepare(keys, values)`` once per N, then ``run()``; ``result()`` -> numpy."""

    host = False
    stable = True

    def __init__(self, name: str, rt):
        self.name, self.rt = name, rt

    def sync(self):
        self.rt.queue.finish()


class ClvoxSort(Method):
    def __init__(self, name, rt, fn, on_device=True):
        super().__init__(name, rt)
        self.fn, self.on_device = fn, on_device
        self.host = not on_device

    def prepare(self, keys, values):
        import pyopencl.array as cla
        if self.on_device:
            self.args = (cla.to_device(self.rt.queue, keys), cla.to_device(self.rt.queue, values))
        else:
            self.args = (keys, values)
        self.kw = {} if self.on_device else {"device": self.rt.device}
        self.out = None

    def run(self):
        self.out = None
        self.out = self.fn(*self.args, **self.kw)

    def result(self):
        k, v = self.out
        return (k.get(), v.get()) if self.on_device else (k, v)


class PyopenclRadix(Method):
    def prepare(self, keys, values):
        import pyopencl.array as cla
        import pyopencl.tools as clt
        from pyopencl.algorithm import RadixSort

        if not hasattr(self, "sorter"):
            key = "(as_uint(keys[i]) ^ ((uint)((int)as_uint(keys[i]) >> 31) | 0x80000000u))"
            self.sorter = RadixSort(self.rt.context, "float *keys, uint *values", key_expr=key,
                                    sort_arg_names=["keys", "values"])
            self.pool = clt.MemoryPool(clt.ImmediateAllocator(self.rt.queue))
        self.args = (cla.to_device(self.rt.queue, keys), cla.to_device(self.rt.queue, values))
        self.out = None

    def run(self):
        self.out = None
        (k, v), _ = self.sorter(*self.args, key_bits=32, queue=self.rt.queue, allocator=self.pool)
        self.out = (k, v)

    def result(self):
        return self.out[0].get(), self.out[1].get()


class PyopenclBitonic(Method):
    stable = False

    def prepare(self, keys, values):
        import pyopencl.array as cla
        from pyopencl.bitonic_sort import BitonicSort

        if len(keys) & (len(keys) - 1):
            raise NotImplementedError("powers of two only")
        if not hasattr(self, "sorter"):
            self.sorter = BitonicSort(self.rt.context)
        self.src = (cla.to_device(self.rt.queue, keys), cla.to_device(self.rt.queue, values))
        self.out = None

    def run(self):
        self.out = None
        k, v = self.src[0].copy(), self.src[1].copy()  # it sorts in place: the copies are part of the cost
        k, _ = self.sorter(k, idx=v, queue=self.rt.queue)
        self.out = (k, v)

    def result(self):
        return self.out[0].get(), self.out[1].get()


class NumpySort(Method):
    host = True

    def __init__(self, name, rt, variant):
        super().__init__(name, rt)
        self.variant = variant
        self.stable = variant != "argsort"

    def sync(self):
        pass

    def prepare(self, keys, values):
        self.keys, self.values, self.out = keys, values, None

    def run(self):
        self.out = None
        k, v = self.keys, self.values
        if self.variant == "packed":
            p = np.sort((order_key(k).astype(np.uint64) << np.uint64(32)) | v)
            self.out = (order_key_inverse((p >> np.uint64(32)).astype(np.uint32)), p.astype(np.uint32))
        else:
            o = np.argsort(k, kind="stable" if self.variant == "stable" else None)
            self.out = (k[o], v[o])

    def result(self):
        return self.out


class TorchSort(Method):
    def __init__(self, name, rt, torch):
        super().__init__(name, rt)
        self.torch = torch

    def sync(self):
        self.torch.cuda.synchronize()

    def prepare(self, keys, values):
        t = self.torch
        self.k = t.from_numpy(keys).cuda()
        self.v = t.from_numpy(values.view(np.int32)).cuda()
        self.out = None

    def run(self):
        self.out = None
        sk, idx = self.torch.sort(self.k, stable=True)
        self.out = (sk, self.v[idx])

    def result(self):
        return self.out[0].cpu().numpy(), self.out[1].cpu().numpy().view(np.uint32)


class CupySort(Method):
    def __init__(self, name, rt, cupy):
        super().__init__(name, rt)
        self.cp = cupy

    def sync(self):
        self.cp.cuda.Device().synchronize()

    def prepare(self, keys, values):
        self.k, self.v = self.cp.asarray(keys), self.cp.asarray(values)
        self.out = None

    def run(self):
        self.out = None
        o = self.cp.argsort(self.k)
        self.out = (self.k[o], self.v[o])

    def result(self):
        return self.cp.asnumpy(self.out[0]), self.cp.asnumpy(self.out[1])


def methods(rt) -> list[Method]:
    from clvox import sort

    ms: list[Method] = [ClvoxSort("clvox-radix", rt, sort.radix_sort), ClvoxSort("clvox-bitonic", rt, sort.bitonic_sort),
                        ClvoxSort("clvox-radix-numpy", rt, sort.radix_sort, on_device=False),
                        PyopenclRadix("pyopencl-radix", rt), PyopenclBitonic("pyopencl-bitonic", rt),
                        NumpySort("numpy-argsort", rt, "argsort"), NumpySort("numpy-stable", rt, "stable"),
                        NumpySort("numpy-packed", rt, "packed")]
    if rt.is_gpu:
        try:
            import torch
            if torch.cuda.is_available():
                ms.append(TorchSort("torch-sort", rt, torch))
        except ImportError:
            print("torch not importable: torch-sort skipped")
        try:
            import cupy
            cupy.cuda.Device().compute_capability
            ms.append(CupySort("cupy-argsort", rt, cupy))
        except Exception as exc:  # noqa: BLE001 - any failure to load CUDA through cupy means: skip it
            print(f"cupy not usable ({type(exc).__name__}): cupy-argsort skipped")
    return ms


def check(keys, values, out_keys, out_values, ref_keys, ref_values) -> dict:
    out_keys, out_values = np.asarray(out_keys), np.asarray(out_values)
    keys_ok = out_keys.shape == ref_keys.shape and np.array_equal(out_keys.view(np.uint32), ref_keys.view(np.uint32))
    perm = out_values.astype(np.int64)
    pairs_ok = bool(keys_ok and (len(perm) == 0 or (perm.min() >= 0 and perm.max() < len(keys)
                    and (np.bincount(perm, minlength=len(keys)) == 1).all()
                    and np.array_equal(keys[perm].view(np.uint32), out_keys.view(np.uint32)))))
    return {"keys_sorted": bool(keys_ok), "pairs_kept": pairs_ok,
            "stable_order": bool(pairs_ok and np.array_equal(out_values, ref_values))}


def time_method(m: Method, keys, values, repeat: int, budget: float) -> dict:
    """Best and median of ``repeat`` timed runs after a warm-up (kernel builds, pools); fewer
    (at least 2) once the runs have taken ``budget`` seconds."""
    m.prepare(keys, values)
    m.sync()
    m.run()
    m.sync()
    times = []
    for _ in range(repeat):
        gc.collect()
        t0 = time.perf_counter()
        m.run()
        m.sync()
        times.append(time.perf_counter() - t0)
        if len(times) >= 2 and sum(times) > budget:
            break
    return {"seconds_best": min(times), "seconds_median": float(np.median(times)), "seconds_all": times}


def plot(rows, title: str, path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from clvox.files import atomic_path

    fig, ax = plt.subplots(figsize=(8, 5.5))
    names = list(dict.fromkeys(r["method"] for r in rows))
    for name in names:
        rs = [r for r in rows if r["method"] == name and "mkeys_per_s" in r]
        if not rs:
            continue
        style = "-" if name.startswith("clvox") else "--"
        line, = ax.plot([r["n"] for r in rs], [r["mkeys_per_s"] for r in rs], style, marker="o", ms=3, label=name)
        bad = [r for r in rs if not r["correct"]]
        if bad:
            ax.plot([r["n"] for r in bad], [r["mkeys_per_s"] for r in bad], "x", color=line.get_color(), ms=9)
    ax.set_xscale("log", base=2)
    ax.set_yscale("log")
    ax.set_xlabel("N (key-value pairs)")
    ax.set_ylabel("Mkeys/s")
    ax.set_title(title + "\n(solid: clvox; x: wrong result)", fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=120)
    plt.close(fig)
    print(f"wrote {path}")


def main() -> None:
    p = parser(__doc__)
    p.add_argument("--quick", action="store_true", help="small sizes only (2^12, 2^14, 2^16), 2 repeats: a check")
    p.add_argument("--sizes", type=int, nargs="+", help="N values (default 2^16 ... 2^24, plus 35.2M on a GPU)")
    p.add_argument("--repeat", type=int, default=5, help="timed runs per method and N (best is reported)")
    p.add_argument("--max-seconds", type=float, default=10.0, help="skip larger N for a method slower than this")
    p.add_argument("--budget", type=float, default=4.0, help="seconds of timed runs per method and N (at least 2 runs)")
    p.add_argument("--methods", nargs="+", help="run only these methods (names as listed above)")
    args = p.parse_args()
    rt = get_runtime(args.device)
    print(f"device: {rt.name}  (tunables: {clvox.sorting.tuning(rt)})")
    if args.sizes:
        sizes = args.sizes
    elif args.quick:
        sizes = [2**12, 2**14, 2**16]
    else:
        sizes = [2**k for k in range(16, 25)] + ([PAPER_LARGEST] if rt.is_gpu else [])
    repeat = 2 if args.quick and args.repeat == p.get_default("repeat") else args.repeat
    ms = [m for m in methods(rt) if not args.methods or m.name in args.methods]
    rng = np.random.default_rng(2024)
    rows, too_slow = [], set()
    for n in sizes:
        keys = rng.random(n, dtype=np.float32)
        values = np.arange(n, dtype=np.uint32)
        order = np.argsort(keys, kind="stable")
        ref_keys, ref_values = keys[order], values[order]
        for m in ms:
            row = {"method": m.name, "n": n, "host": m.host, "claims_stable": m.stable}
            if m.name in too_slow:
                row["skipped"] = f"a smaller N took over {args.max_seconds} s"
                rows.append(row)
                continue
            try:
                row.update(time_method(m, keys, values, repeat, args.budget))
            except NotImplementedError as exc:
                row["skipped"] = str(exc)
                rows.append(row)
                continue
            row["mkeys_per_s"] = n / row["seconds_best"] / 1e6
            row["mkeys_per_s_median"] = n / row["seconds_median"] / 1e6
            row.update(check(keys, values, *m.result(), ref_keys, ref_values))
            row["correct"] = row["pairs_kept"] and (row["stable_order"] or not m.stable)
            m.out = None
            if row["seconds_best"] > args.max_seconds:
                too_slow.add(m.name)
            rows.append(row)
            print(f"N={n:>9} {m.name:18s} {row['mkeys_per_s']:9.2f} Mkeys/s (median {row['mkeys_per_s_median']:8.2f})"
                  f"  {'ok' if row['correct'] else 'WRONG'}{'' if row['stable_order'] else ' (unstable order)'}",
                  flush=True)
        del keys, values, order, ref_keys, ref_values
    out = write_results("sort", rt, {"keys": "float32 uniform [0,1)", "values": "uint32 0..N-1",
                                     "repeat": repeat, "tuning": repr(clvox.sorting.tuning(rt)), "rows": rows},
                        args.out)
    plot(rows, f"key-value sort throughput, {rt.name}", out.with_suffix(".png") if args.out else
         RESULTS / f"sort-{device_tag(rt)}.png")


if __name__ == "__main__":
    main()
