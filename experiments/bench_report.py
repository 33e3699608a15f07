"""The benchmark's outputs from a ``bench.json`` dict: the derived ratios and targets
(``derive``), the throughput figure, the tables printed by ``python -m experiments.benchmark``
and the user guide's table (``table``, docs/guide/benchmark.md)."""

from __future__ import annotations

import matplotlib
import matplotlib.pyplot as plt

from ftcjax.cli import save_figure


def plot(res, path):
    """Forward throughput against B from a ``bench.json`` dict: each device count with the default
    micro-batch (solid) and the fixed baseline micro-batch (dashed), and the NumPy reference."""
    matplotlib.use("Agg")
    fig, ax = plt.subplots(figsize=(6, 4))
    for d, rows in res["forward"].items():
        line, = ax.loglog([r["B"] for r in rows], [r["sample_steps_per_s"] for r in rows], "o-",
                          label=f"JAX, {d} device(s), micro_batch {res['settings']['micro_batch']}")
        base = [r for r in rows if "baseline" in r]
        if base:
            ax.loglog(
                [r["B"] for r in base],
                [r["baseline"]["sample_steps_per_s"] for r in base],
                "x--",
                color=line.get_color(),
                label=f"JAX, {d} device(s), micro_batch {base[0]['baseline']['micro_batch']}",
            )
    ax.loglog([r["B"] for r in res["numpy"]], [r["sample_steps_per_s"] for r in res["numpy"]], "s:", color="k",
              label="NumPy reference")
    ax.axhline(6.5e6, color="r", lw=0.8, label="target 6.5e6 (B = 4096)")
    ax.set_xlabel("batch size B")
    ax.set_ylabel("sample-steps / s")
    ax.set_title(f"closed-loop throughput ({res['settings']['dtype']}, {res['settings']['cores']} cores)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, path, dpi=110)
    plt.close(fig)


def _fmt(v, spec):
    return "n/a" if v is None or v != v else format(v, spec)


def _kernel_rows(res, d, census):
    """The table's rows of the fusion census: kernels and bytes per step, fused against vmap,
    the gradient's loops."""
    grad = res["fusion_census"].get("gradient_loops", [])
    roles = ", ".join(x["role"] for x in grad) if all("role" in x for x in grad) else "largest first"
    return [
        (
            "kernels per step / bytes materialised per sample-step (forward loop)",
            f"{census['kernels_per_step']} / {census['bytes_materialised_per_sample_step']:.0f} B",
            "",
        ),
        (
            "kernels per step, forward loop, groups of 64: fused / vmap engine",
            f"{res['fusion_census']['64']['kernels_per_step']} / "
            f"{res['fusion_census']['vmap']['64']['kernels_per_step']}",
            "<= 40",
        )
        if "vmap" in res["fusion_census"]
        else None,
        (
            f"kernels per step, the gradient's loops ({roles})",
            " + ".join(str(x["kernels_per_step"]) for x in grad)
            + f" = {d['gradient_kernels_over_forward']:.1f}x the forward loop's",
            "<= 4x",
        )
        if "gradient_loops" in res["fusion_census"]
        else None,
    ]


def table(res) -> str:
    """The benchmark table of docs/guide/benchmark.md (markdown) from a ``bench.json`` dict."""
    d, f, s = res["derived"], res["forward"], res["settings"]
    alld = {r["B"]: r for r in f[max(f, key=int)]}
    grad = res["grad"][max(res["grad"], key=int)]
    census = res["fusion_census"].get("512") or next(iter(res["fusion_census"].values()))
    rows = [
        ("forward, B = 4096, all devices", f"{alld[4096]['sample_steps_per_s']:.3g} sample-steps/s", ">= 6.5e6"),
        ("forward, B = 16384, all devices", f"{alld[16384]['sample_steps_per_s']:.3g} sample-steps/s", "")
        if 16384 in alld
        else None,
        (
            f"reverse-mode gradient of the tuning loss, B = {grad['B']}",
            f"{grad['sample_steps_per_s']:.3g} sample-steps/s",
            "",
        ),
        ("gradient / forward, B = 1024", _fmt(d["grad_over_forward_B1024_all_devices"], ".3f"), ">= 0.25"),
        ("first compile, B = 1024, 1 device", _fmt(d["first_compile_s_B1024"], ".1f") + " s", "<= 10 s"),
        (
            "NumPy reference ratio, B = 64 / 4096",
            f"{d['speedup_vs_numpy_B64']:.0f}x / {d['speedup_vs_numpy_B4096']:.1f}x",
            ">= 150x / >= 10x",
        ),
        ("gradient peak RSS, 1,024 x 20 s", f"{res['grad_memory']['peak_rss_GiB']:.2f} GiB", "<= 4 GB")
        if "grad_memory" in res
        else None,
        (
            f"the tuner's whole step (tuning.core.step), {res['tuning_step']['B']} x "
            f"{res['tuning_step']['steps'] * s['dt']:g} s, float64",
            f"{res['tuning_step']['seconds']:.1f} s per step (first call {res['tuning_step']['first_call_s']:.0f} s)",
            "",
        )
        if "tuning_step" in res
        else None,
        *_kernel_rows(res, d, census),
        (
            "forward, fused / vmap engine (same process), B = 64 / 1024 / 4096",
            " / ".join(_fmt(d.get(f"fused_over_vmap_engine_B{B}"), ".2f") + "x" for B in (64, 1024, 4096)),
            "",
        )
        if "fused_over_vmap_engine_B4096" in d
        else None,
        (
            "against the engine before the fused step (vmap, no multi-output fusion): forward B = 4096 / gradient",
            _fmt(d.get("forward_over_previous_engine_B4096"), ".2f") + "x / "
            + _fmt(d.get("grad_over_previous_engine_grad"), ".2f") + "x",
            "",
        )
        if "grad_over_previous_engine_grad" in d
        else None,
        (
            "fraction of the matmul rate reached (XLA's flops per sample-step x the best forward rate)",
            f"{100 * d['fraction_of_matmul_peak']:.1f} %",
            ">= 15 %",
        ),
        (
            "float32 2048^2 matmul rate per device (the machine's hour)",
            f"{res['flops']['matmul_flops_per_s']:.3g} flop/s",
            "",
        ),
        ("the machine's gauge over the run (`experiments.gauge`, all devices; lower is a faster hour)",
         f"{s['gauge']['loop_us']:.2f} us per loop iteration", "") if "gauge" in s else None,
    ]
    if "peer" in res:
        for B, r in res["peer"]["ratio_median"].items():
            rows.append(
                (
                    f"ftcjax / {res['peer']['name']} forward, B = {B}, {res['peer']['devices']} devices "
                    f"(median of {len(res['peer']['rounds']) // len(res['peer']['ratio_median'])} interleaved rounds)",
                    f"{r:.2f}x",
                    "",
                )
            )
    head = (f"{s['dtype']}, dt = {s['dt'] * 1e3:g} ms, {s['cores']} cores\n\n"
            "| quantity | measured | target |\n|---|---|---|\n")
    return head + "\n".join(f"| {a} | {b} | {c} |" for a, b, c in filter(None, rows)) + "\n"


def report(res, args):
    """The tables on stdout."""
    f = res["flops"]
    print(f"\n{'devices':>7} {'B':>6} {'steps':>6} {'micro':>5} {'sample-steps/s':>15} {'compile s':>9} "
          f"{'baseline micro':>14} {'sample-steps/s':>15}")
    for d, rows in res["forward"].items():
        for r in rows:
            b = r.get("baseline")
            tail = f" {b['micro_batch']:>14} {b['sample_steps_per_s']:>15.3g}" if b else ""
            print(f"{d:>7} {r['B']:>6} {r['steps']:>6} {r['micro_batch']:>5} {r['sample_steps_per_s']:>15.3g} "
                  f"{r['compile_s']:>9.1f}{tail}")
    for mb, c in res["fusion_census"].items():
        if "kernels_per_step" not in c:          # the vmap engine's and the gradient's counts
            continue
        print(
            f"step loop, micro_batch {mb}: {c['kernels_per_step']} kernels per step ({c['fusions_per_step']} fusions, "
            f"{c['small_kernels_le3_ops']} of <= 3 ops), {c['bytes_materialised_per_sample_step']:.0f} B "
            "materialised per sample-step"
        )
    for r in res["numpy"]:
        print(f"{'numpy':>7} {r['B']:>6} {r['steps']:>6} {r['sample_steps_per_s']:>15.3g}")
    for d, r in res["grad"].items():
        print(f"grad, {d} device(s), B={r['B']}: {r['sample_steps_per_s']:.3g} sample-steps/s")
    if "grad_memory" in res:
        print(
            f"grad peak RSS, 1024 x {res['grad_memory']['steps']} steps: {res['grad_memory']['peak_rss_GiB']:.2f} GiB "
            f"({res['grad_memory']['seconds']:.0f} s)"
        )
    print(
        f"flops/sample-step {f['flops_per_sample_step']:.0f}; "
        f"matmul peak {f['matmul_flops_per_s']:.3g} flop/s per device; "
        f"fraction reached {res['derived']['fraction_of_matmul_peak']:.3%}"
    )
    for k, v in res["targets"].items():
        print(f"  {k}: {v}")


def derive(args, res):
    """Ratios and the targets' figures from the timings."""
    alld = res["forward"][str(args.devices)]
    by_b = {r["B"]: r for r in alld}
    np_by_b = {r["B"]: r for r in res["numpy"]}
    f = res["flops"]
    best = max(r["sample_steps_per_s"] for r in alld)
    res["derived"] = {
        "speedup_vs_numpy_B64": by_b.get(64, {}).get("sample_steps_per_s", float("nan"))
        / np_by_b[64]["sample_steps_per_s"],
        "speedup_vs_numpy_B4096": by_b.get(4096, {}).get("sample_steps_per_s", float("nan"))
        / np_by_b[4096]["sample_steps_per_s"],
        "first_compile_s_B1024": next((r["compile_s"] for r in res["forward"]["1"] if r["B"] == 1024), None),
        "grad_over_forward_B1024_all_devices": res["grad"][str(args.devices)]["sample_steps_per_s"]
        / by_b.get(1024, {}).get("sample_steps_per_s", float("nan")),
        "achieved_flops_per_s": best * f["flops_per_sample_step"],
        "fraction_of_matmul_peak": best * f["flops_per_sample_step"] / (f["matmul_flops_per_s"] * args.devices),
    }
    d = res["derived"]
    for B in args.engine_batches:
        r = by_b.get(B, {})
        if "vmap_engine" in r:
            d[f"fused_over_vmap_engine_B{B}"] = r["sample_steps_per_s"] / r["vmap_engine"]["sample_steps_per_s"]
    if "previous" in res:
        prev = {r["B"]: r for r in res["previous"]["forward"]}
        for B in (64, 1024, 4096):
            if B in prev and B in by_b:
                d[f"forward_over_previous_engine_B{B}"] = by_b[B]["sample_steps_per_s"] / prev[B]["sample_steps_per_s"]
        d["grad_over_previous_engine_grad"] = (res["grad"][str(args.devices)]["sample_steps_per_s"]
                                               / res["previous"]["grad"]["sample_steps_per_s"])
    c = res["fusion_census"]
    fwd_k = c["64"]["kernels_per_step"]
    grad_k = sum(x["kernels_per_step"] for x in c.get("gradient_loops", []))
    d["kernels_forward_loop_mb64"] = fwd_k
    d["kernels_gradient_loops_mb64"] = grad_k
    d["gradient_kernels_over_forward"] = grad_k / fwd_k
    res["targets"] = {
        "forward_B4096_all_devices >= 6.5e6": by_b.get(4096, {}).get("sample_steps_per_s"),
        "numpy_speedup_B4096 >= 10": res["derived"]["speedup_vs_numpy_B4096"],
        "numpy_speedup_B64 >= 150": res["derived"]["speedup_vs_numpy_B64"],
        "grad / forward at B1024 >= 0.25": res["derived"]["grad_over_forward_B1024_all_devices"],
        "grad_memory_GiB <= 3.73 (4 GB)": res.get("grad_memory", {}).get("peak_rss_GiB"),
        "first_compile_s <= 10": res["derived"]["first_compile_s_B1024"],
        "kernels per step, forward loop <= 40": fwd_k,
        "kernels per step, all gradient loops <= 4x the forward's": d["gradient_kernels_over_forward"],
        "fraction of the matmul rate, best B >= 0.15": res["derived"]["fraction_of_matmul_peak"],
    }
