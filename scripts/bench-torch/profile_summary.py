#!/usr/bin/env python3
"""Per-stage summary of a `perf record` profile of a training workload: gemm / elementwise / allocation and
copies / autodiff graph / other, as shares of the process's samples (self time, by symbol).

    perf record -i -F 499 -o P.data routerlt bench train-vs-torch --only specialist ...   # -i: ours only
    python3 scripts/bench-torch/profile_summary.py P.data
"""

import re
import subprocess
import sys

STAGES = [
    ("gemm", re.compile(r"^gemm|gemm_common|gemm_f32")),
    ("elementwise and reductions", re.compile(
        r"burn_flex::(ops::(binary|unary|activation|reduce|comparison|mask|expand)|zip|simd)|macerator|"
        r"routerlt_learn::kernels|pulp::|"
        r"expm1f|tanhf|erff?$|__exp|__log|libm|exp(f)?$|powf|sqrtf")),
    ("allocation, copies, page faults", re.compile(
        r"memmove|memcpy|memset|malloc|_int_free|_int_malloc|cfree|free$|realloc|from_iter|to_vec|clone|"
        r"page_fault|clear_page|unmap_page|filled_typed|copy_2d_tiled|alloc::|aligned|mmap|munmap|zap_|do_anonymous")),
    ("autodiff graph and dispatch", re.compile(r"burn_autodiff|burn_dispatch|burn_tensor|burn_backend|hashbrown")),
]


def main():
    out = subprocess.run(
        ["perf", "report", "-i", sys.argv[1], "--no-children", "--sort", "symbol", "--stdio", "-g", "none"],
        capture_output=True, text=True, check=True).stdout
    totals = {name: 0.0 for name, _ in STAGES}
    totals["other"] = 0.0
    for line in out.splitlines():
        m = re.match(r"\s*([\d.]+)%\s+\[[.k]\]\s+(.*\S)", line)
        if not m:
            continue
        pct, sym = float(m.group(1)), m.group(2)
        for name, rx in STAGES:
            if rx.search(sym):
                totals[name] += pct
                break
        else:
            totals["other"] += pct
    for name, pct in totals.items():
        print(f"{name:<34} {pct:5.1f} %")


if __name__ == "__main__":
    main()
