"""A training step of the paper-size PointNetVLAD against this machine's own matmul limit.

The configuration is fixed so that the figure cannot be bought by shrinking the model: PointNetVLAD
as published (1024-d point features, 64 clusters, both transforms, context gating), one batch of
16 clouds × 4096 points, forward + backward + an Adam step. Its FLOPs are counted by torch's
``FlopCounterMode`` (matmuls, convolutions, bmm: the arithmetic that a GEMM limit bounds), then
divided by the measured step time, and compared with the GEMM throughput the same process reaches
on a large square matmul (the best of a few sizes). Target: at least 0.35 of it.

    python benchmarks/matmul_fraction.py                 # 2 threads (the machine's cores)
    python benchmarks/matmul_fraction.py --threads 1 --reps 3
    python benchmarks/matmul_fraction.py --profile       # also the top operators by self time
"""

from __future__ import annotations

import argparse
import contextlib
import sys
import time
from pathlib import Path

import torch
from torch.utils.flop_counter import FlopCounterMode

from kdfplus_pl.models.pointnetvlad import PointNetVLAD

sys.path.insert(0, str(Path(__file__).parent))
from _timing import median_time


def gemm_gflops(reps: int = 5) -> tuple[float, int]:
    """Best sustained float32 GEMM rate (GFLOP/s) over a few square sizes, and the size that gave it."""
    best = (0.0, 0)
    for n in (1024, 2048, 3072):
        a, b = torch.randn(n, n), torch.randn(n, n)
        a @ b  # warm-up
        times = []
        for _ in range(reps):
            t = time.perf_counter()
            a @ b
            times.append(time.perf_counter() - t)
        rate = 2 * n**3 / min(times) / 1e9
        best = max(best, (rate, n))
    return best


def published_stn_forward(self, x: torch.Tensor) -> torch.Tensor:
    """The STN as first written (ReLU over every point, then the max): the "before" of docs/benchmarks.md."""
    import torch.nn.functional as F

    from kdfplus_pl.models.pointnetvlad import pointwise

    b = x.shape[0]
    x = pointwise(pointwise(x, self.conv1, self.bn1), self.conv2, self.bn2)
    x = pointwise(x, self.conv3, self.bn3).amax(dim=1)
    x = F.relu(self.bn4(self.fc1(x)))
    x = F.relu(self.bn5(self.fc2(x)))
    return (self.fc3(x) + self.identity).view(b, self.k, self.k)


@contextlib.contextmanager
def published_stn():
    """Run every STN as first written, for the FLOP count of the workload and the "before" timing."""
    from kdfplus_pl.models.pointnetvlad import STN

    current = STN.forward
    STN.forward = published_stn_forward
    try:
        yield
    finally:
        STN.forward = current


def step(model: torch.nn.Module, opt: torch.optim.Optimizer, clouds: torch.Tensor) -> None:
    opt.zero_grad(set_to_none=True)
    # A stand-in for the triplet loss: the arithmetic that matters is the backbone's, forward and backward.
    model(clouds, gem_rows=False)["embedding"].square().mean().backward()
    opt.step()


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--reps", type=int, default=5)
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--points", type=int, default=4096)
    p.add_argument("--profile", action="store_true")
    p.add_argument(
        "--before", action="store_true", help="also time the STN as first written (ReLU over every point, then amax)"
    )
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)

    model = PointNetVLAD().train()  # the published sizes
    opt = torch.optim.Adam(model.parameters(), lr=1e-4, weight_decay=1e-3)
    clouds = torch.rand(args.batch, args.points, 3) * 2 - 1

    with published_stn(), FlopCounterMode(display=False) as counter:  # the workload, as published
        step(model, opt, clouds)
    flops = counter.get_total_flops()
    with FlopCounterMode(display=False) as counter:
        step(model, opt, clouds)
    flops_now = counter.get_total_flops()

    gemm, n = gemm_gflops()
    t_step = median_time(lambda: step(model, opt, clouds), args.reps)
    gemm_after, _ = gemm_gflops()  # measured on both sides of the step times: the machine drifts
    gemm = max(gemm, gemm_after)
    if args.before:
        with published_stn():
            t_before = median_time(lambda: step(model, opt, clouds), args.reps)

    rate = flops / t_step / 1e9
    print(
        f"PointNetVLAD (published sizes), {args.batch} clouds x {args.points} points, "
        f"{args.threads} thread(s), torch {torch.__version__}"
    )
    print(
        f"  counted FLOPs per training step: {flops / 1e9:.1f} GFLOP as published ({flops_now / 1e9:.1f} GFLOP "
        "computed here: the STNs' fused max layers skip the mostly-zero part of their backward)"
    )
    print(f"  step time (median of {args.reps}): {t_step:.3f} s  = {args.batch / t_step:.2f} clouds/s")
    print(f"  achieved: {rate:.1f} GFLOP/s; machine GEMM limit: {gemm:.1f} GFLOP/s ({n}x{n} float32 matmul)")
    print(
        f"  fraction of the GEMM limit: {rate / gemm:.2f}  (target >= 0.35; the published step's FLOPs over "
        f"this step's time; {flops_now / t_step / 1e9 / gemm:.2f} with the FLOPs actually computed)"
    )
    if args.before:
        print(
            f"  before (STN: ReLU over every point, then max): {t_before:.3f} s, fraction "
            f"{flops / t_before / 1e9 / gemm:.2f}; now / before = {t_step / t_before:.2f}"
        )

    if args.profile:
        from torch.profiler import ProfilerActivity, profile

        with profile(activities=[ProfilerActivity.CPU]) as prof:
            step(model, opt, clouds)
        print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=18))


if __name__ == "__main__":
    main()
