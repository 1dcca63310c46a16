"""The run's records checked against the targets and written as markdown and a plot."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..reporting import TargetCheck, pyplot, save_figure, table
from .spec import (
    START_DROP,
    CIRCLE,
    C_NETWORK,
    C_TAYLOR_MAX_PARAMS,
    EFFICIENCY_MIN_PARAMS,
    METHODS,
    MM_ROWS,
    MM_WIDTH,
    MX,
    MX_CASADI,
    NAIVE_COMPILE_LIMIT_S,
    NETWORKS,
    NOMINAL,
    NOMINAL_MODELS,
    PAPER_TABLE2_HZ,
    PAPER_TABLE3_MS,
    PLANT_LABEL,
    TARGETS,
)

# ------------------------------------------------------------------------------------------------
# evaluation


def find(records, model: str, method: str, variant: str | None = None, plant: str | None = None) -> dict | None:
    """The record of ``model`` (name or alias) and ``method`` on ``plant`` (default: any); for
    naive the primary variant (casadi-backend where it ran, else mx-codegen) unless ``variant``
    is given."""
    cands = [
        r
        for r in records
        if (r["model"] == model or model in r["aliases"])
        and r["method"] == method
        and (variant is None or r["variant"] == variant)
        and (plant is None or r.get("plant") == plant)
    ]
    ok = [r for r in cands if r["status"] == "ok"]
    pool = ok or cands
    if not pool:
        return None
    order = {"casadi-backend": 0, MX: 1, MX_CASADI: 2}
    return sorted(pool, key=lambda r: order.get(r["variant"], 0))[0]


def target_checks(records, meta) -> list[dict]:
    """The issue's targets: {"target", "measured", "limit", "ok" (None: not measured), "note"}.
    The speed-up and the network efficiency on the double integrator (the paper's Table II
    setting), the step times on the quadrotor (Table III)."""
    out = []
    DI, QUAD = "double_integrator", "quadrotor"

    def add(target, measured, limit, ok, note=""):
        out.append(TargetCheck(target, ok, measured, limit, note).to_dict())

    n = find(records, "5x128", "naive", plant=DI)
    found = {m: find(records, "5x128", m, plant=DI) for m in ("ours-torch", "c-taylor")}
    ours = [r for r in found.values() if r and r["status"] == "ok"]
    label = "5x128 (double integrator): ours (the faster of ours-torch and c-taylor) rate / naive rate"
    if ours and n and n["status"] == "ok":
        best = max(ours, key=lambda r: r["hz"])
        each = "; ".join(f"{r['method']} {r['hz'] / n['hz']:.1f}x ({r['step_us']:.0f} µs)" for r in ours)
        note = f"{each}; naive {n['step_us'] / 1e3:.2f} ms ({n['variant']}); the paper measured 19x (588 / 31 Hz)"
        ratio = best["hz"] / n["hz"]
        rounds = list(zip(n.get("round_step_us") or [], best.get("round_step_us") or []))
        if len(rounds) > 1:
            # every round timed both under the same load: the median of the rounds' ratios
            per = [a / b for a, b in rounds]
            ratio = float(np.median(per))
            note = (
                f"median of the {len(per)} rounds' ratios, {best['method']}: "
                + " / ".join(f"{v:.1f}x" for v in per)
                + f"; medians of all steps: {note}"
            )
        o = found["ours-torch"]
        if o and o["status"] == "ok" and o.get("matmul_fused_us"):
            note += (
                f"; ours-torch: network {o['network_us']:.0f} of {o['step_us']:.0f} µs, its arithmetic as bare "
                f"matrix products {o['matmul_fused_us']:.0f} µs"
            )
            nominal = find(records, "nominal", "nominal", plant=DI)
            if nominal and nominal["status"] == "ok":
                # what the torch path could reach with no cost beyond the bare products and the network-free solver
                floor = o["matmul_fused_us"] + nominal["step_us"]
                note += (
                    f", so at most {n['step_us'] / floor:.0f}x with nothing but those products and the "
                    f"network-free solver ({nominal['step_us']:.1f} µs)"
                )
        printed = find(records, "5x128", "naive", variant=MX_CASADI, plant=DI)
        if printed and printed["status"] == "ok" and printed is not n:
            note += f"; against the naive C as CasADi prints it ({printed['step_us'] / 1e3:.1f} ms): " + ", ".join(
                f"{r['method']} {r['hz'] * printed['step_us'] / 1e6:.0f}x" for r in ours
            )
        add(label, ratio, f">= {TARGETS['speedup_5x128']:.0f}x", ratio >= TARGETS["speedup_5x128"], note)
    else:
        add(label, None, f">= {TARGETS['speedup_5x128']:.0f}x", None, "not measured")
    for model, method, key in (
        ("N-3-32", "ours-torch", "ours_step_N-3-32_us"),
        ("N-5-128", "ours-torch", "ours_step_N-5-128_us"),
        ("N-3-32", "c-taylor", "c-taylor_step_N-3-32_us"),
    ):
        r = find(records, model, method, plant=QUAD)
        label = f"{model} (quadrotor): {method} median full step"
        if r and r["status"] == "ok":
            note = f"network {r['network_us']:.1f}, prepare {r['prepare_us']:.1f}, feedback {r['feedback_us']:.1f} µs"
            if r.get("round_step_us"):
                note += "; round medians " + " / ".join(f"{v:.0f}" for v in r["round_step_us"]) + " µs"
            add(label, r["step_us"], f"<= {TARGETS[key]:.0f} µs", r["step_us"] <= TARGETS[key], note)
        else:
            add(label, None, f"<= {TARGETS[key]:.0f} µs", None, "not measured")
    _c_exact_targets(records, add)
    big = [
        r
        for r in records
        if r["method"] == "ours-torch" and r.get("plant") == DI and r.get("network_vs_min") is not None
    ]
    for r in big:
        add(
            f"{r['model']} (double integrator, {r['params'] / 1e6:.2f} M params): network phase / minimal arithmetic",
            r["network_vs_min"],
            f"<= {TARGETS['network_vs_min']:.0f}x",
            r["network_vs_min"] <= TARGETS["network_vs_min"],
            f"median over the rounds ({' / '.join(f'{v:.2f}' for v in r['network_vs_min_rounds'])}); network "
            f"{r['network_us']:.0f} µs, minimum {r['network_min_us']:.0f} µs at "
            f"{meta['mm_rate_gflops']:.1f} GFLOP/s; "
            f"its arithmetic as bare matrix products: {r['matmul_fused_us']:.0f} µs stacked into one product per "
            f"layer, {r['matmul_separate_us']:.0f} µs as two (values, tangents)",
        )
    if not big:
        add(
            f"models >= {EFFICIENCY_MIN_PARAMS / 1e6:.0f} M params (double integrator): network phase / minimal "
            "arithmetic",
            None,
            f"<= {TARGETS['network_vs_min']:.0f}x",
            None,
            "no such model in this run",
        )
    return out


def _c_exact_targets(records, add) -> None:
    """c-exact's targets: its network phase against c-taylor's (N-3-32, quadrotor), its step against c-taylor's
    (N-3-32) and against the exact-network naive's at every quadrotor size (Table III) and at every
    double-integrator size the casadi backend builds."""
    QUAD = "quadrotor"
    ok = lambda r: r is not None and r["status"] == "ok"  # noqa: E731
    ce, ct = find(records, "N-3-32", "c-exact", plant=QUAD), find(records, "N-3-32", "c-taylor", plant=QUAD)
    lim = TARGETS["c-exact_network_vs_c-taylor"]
    label = "N-3-32 (quadrotor): c-exact network phase / c-taylor's"
    if ok(ce) and ok(ct) and ce.get("network_c_us") and ct.get("network_c_us"):
        rounds = [a / b for a, b in zip(ce.get("network_c_rounds_us", []), ct.get("network_c_rounds_us", []))]
        v = ce["network_c_us"] / ct["network_c_us"]
        add(
            label,
            v,
            f"<= {lim:g}x",
            v <= lim,
            f"{ce['network_c_us']:.1f} against {ct['network_c_us']:.1f} µs (<name>_nmpc_network alone); rounds "
            + " / ".join(f"{x:.2f}" for x in rounds),
        )
    else:
        add(label, None, f"<= {lim:g}x", None, "not measured")
    lim = TARGETS["c-exact_step_vs_c-taylor_N-3-32"]
    label = "N-3-32 (quadrotor): c-exact median full step / c-taylor's"
    if ok(ce) and ok(ct):
        v = ce["step_us"] / ct["step_us"]
        note = f"{ce['step_us']:.1f} against {ct['step_us']:.1f} µs"
        if ce.get("round_step_us") and ct.get("round_step_us"):
            note += "; rounds " + " / ".join(f"{a / b:.2f}" for a, b in zip(ce["round_step_us"], ct["round_step_us"]))
        add(label, v, f"<= {lim:g}x", v <= lim, note)
    else:
        add(label, None, f"<= {lim:g}x", None, "not measured")
    lim = TARGETS["c-exact_step_vs_naive"]
    for m in (m for m in _model_names(records, QUAD) if m in PAPER_TABLE3_MS["naive"]):  # Table III's sizes
        ce, nv = find(records, m, "c-exact", plant=QUAD), find(records, m, "naive", plant=QUAD)
        if not ok(ce):
            continue
        label = f"{m} (quadrotor): c-exact median full step / the naive's (exact network in every RK4 stage)"
        if ok(nv):
            v = ce["step_us"] / nv["step_us"]
            add(
                label,
                v,
                f"<= {lim:g}x",
                v <= lim,
                f"{ce['step_us']:.1f} µs against {nv['step_us']:.1f} µs ({nv['variant']}; the casadi backend refuses "
                "this size)"
                if nv["variant"] != "casadi-backend"
                else f"{ce['step_us']:.1f} µs against {nv['step_us']:.1f} µs (casadi backend)",
            )
        else:
            add(label, None, f"<= {lim:g}x", None, "naive not measured")
    # the casadi backend builds only the small double-integrator networks: there its step is the naive's
    DI = "double_integrator"
    table2 = {n.name for n in NETWORKS if n.plant == DI}  # the benchmark's networks (not a test's tiny ones)
    for m in (m for m in _model_names(records, DI) if m in table2):
        ce, nv = find(records, m, "c-exact", plant=DI), find(records, m, "naive", plant=DI)
        if not ok(ce) or not ok(nv) or nv["variant"] != "casadi-backend":
            continue
        v = ce["step_us"] / nv["step_us"]
        note = f"{ce['step_us']:.1f} µs against {nv['step_us']:.1f} µs (casadi backend)"
        if ce.get("round_step_us") and nv.get("round_step_us"):
            note += "; rounds " + " / ".join(f"{a / b:.3f}" for a, b in zip(ce["round_step_us"], nv["round_step_us"]))
        add(
            f"{m} (double integrator): c-exact median full step / the casadi backend's",
            v,
            f"<= {lim:g}x",
            v <= lim,
            note,
        )


def largest_at(records, rates=(50.0, 100.0), plant: str = "double_integrator") -> dict:
    """{method: {"50": {"model", "params", "hz"} | None, "100": ...}} among the measured models of
    ``plant`` (the paper's Table II setting by default)."""
    out = {}
    for method in METHODS:
        rs = [
            find(records, r["model"], method, plant=plant)
            for r in records
            if r["method"] == method and r.get("plant") == plant
        ]
        rs = [r for r in {id(r): r for r in rs if r}.values() if r["status"] == "ok"]
        out[method] = {}
        for hz in rates:
            fast = [r for r in rs if r["hz"] >= hz]
            best = max(fast, key=lambda r: r["params"]) if fast else None
            out[method][f"{hz:.0f}"] = (
                None if best is None else {"model": best["model"], "params": best["params"], "hz": best["hz"]}
            )
    return out


# ------------------------------------------------------------------------------------------------
# output


def _n(v: int) -> str:
    """12 345 678 (thin groups of three, no commas: the tables use commas between cells' items)."""
    return f"{int(v):,}".replace(",", " ")


def _fmt_ratio(v: float) -> str:
    return f"{v:.2g}x" if v < 10 else f"{v:.0f}x"


def _fmt_us(v) -> str:
    if v is None:
        return "–"
    if v >= 1e5:
        return f"{v / 1e3:,.0f} ms".replace(",", " ")
    if v >= 1e4:
        return f"{v / 1e3:.1f} ms"
    return f"{v:.1f}" if v < 100 else f"{v:.0f}"


def _fmt_hz(v) -> str:
    if v is None:
        return "–"
    if v >= 100:
        return f"{v:.0f}"
    if v >= 1:
        return f"{v:.1f}"
    return f"{v:.3f}"


def _fmt_time(v) -> str:
    """A step time with its unit, like the paper's Table III (µs below 1 ms, else ms)."""
    if v is None:
        return "–"
    if v < 1e3:
        return f"{v:.0f} µs" if v >= 100 else f"{v:.1f} µs"
    return (
        f"{v / 1e3:.2f} ms" if v < 1e4 else f"{v / 1e3:.1f} ms" if v < 1e5 else f"{v / 1e3:,.0f} ms".replace(",", " ")
    )


def _model_names(records, plant: str) -> list[str]:
    rs = [r for r in records if r.get("plant") == plant and r["model"] != NOMINAL]
    return sorted({r["model"] for r in rs}, key=lambda m: (next(r["params"] for r in rs if r["model"] == m), m))


def _vs_naive(rs: dict) -> str:
    """The cells ours-torch/naive, c-taylor/naive and c-exact/naive: how many times longer the naive step takes
    (= the ratio of the control rates)."""
    n = rs.get("naive")
    cells = []
    for meth in ("ours-torch", "c-taylor", "c-exact"):
        o = rs.get(meth)
        ok = o and n and o["status"] == n["status"] == "ok"
        cells.append(_fmt_ratio(n["step_us"] / o["step_us"]) if ok else "")
    return " | ".join(cells)


def _model_rows(records, plant: str):
    """(model, {method: its record or None}, any record of the model) for every model of the plant, in the
    tables' order."""
    for m in _model_names(records, plant):
        rs = {meth: find(records, m, meth, plant=plant) for meth in METHODS}
        yield m, rs, next(r for r in records if r["model"] == m and r.get("plant") == plant)


def _table2(records) -> list[str]:
    """The double integrator's rows, in Hz like the paper's Table II."""
    P = "double_integrator"
    L = [
        "| model | params | ours-torch µs | Hz | c-taylor µs | Hz | c-exact µs | Hz | naive µs | Hz | ours-torch/naive | "
        "c-taylor/naive | c-exact/naive | paper naive Hz | paper RTN Hz | paper RTN/naive |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]

    def paper(k):
        pn, pr = PAPER_TABLE2_HZ["naive"].get(k), PAPER_TABLE2_HZ["rtn"].get(k)
        ratio = _fmt_ratio(pr / pn) if pn and pr else ""
        return f"{pn or ''} | {pr or ''} | {ratio}"

    nom = find(records, NOMINAL, NOMINAL, plant=P)
    if nom and nom["status"] == "ok":
        L.append(
            f"| no network (nominal solver) | 0 | {_fmt_us(nom['step_us'])} | {_fmt_hz(nom['hz'])} | | | | | | | | | "
            f"| {paper('none')} |"
        )
    for m, rs, any_r in _model_rows(records, P):
        cells = []
        for meth in METHODS:
            r = rs[meth]
            if r is None:
                cells += ["", ""]
            elif r["status"] != "ok":
                cells += [r["status"], ""]
            else:
                cells += [_fmt_us(r["step_us"]), _fmt_hz(r["hz"])]
        L.append(
            f"| {' = '.join([m] + any_r['aliases'])} | {_n(any_r['params'])} | "
            + " | ".join(cells)
            + f" | {_vs_naive(rs)} | {paper(m)} |"
        )
    return L


def _table3(records) -> list[str]:
    """The quadrotor's rows, as times per step like the paper's Table III."""
    P = "quadrotor"
    L = [
        "| model | params | ours-torch | c-taylor | c-exact | naive | ours-torch/naive | c-taylor/naive | c-exact/naive "
        "| paper naive | paper RTN |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    nom = find(records, NOMINAL, NOMINAL, plant=P)
    if nom and nom["status"] == "ok":
        L.append(
            f"| no network (nominal solver) | 0 | {_fmt_time(nom['step_us'])} | | | | | | | | "
            f"{PAPER_TABLE3_MS['nominal']} ms |"
        )
    for m, rs, any_r in _model_rows(records, P):
        cells = []
        for meth in METHODS:
            r = rs[meth]
            cells.append("" if r is None else r["status"] if r["status"] != "ok" else _fmt_time(r["step_us"]))
        pn, pr = PAPER_TABLE3_MS["naive"].get(m), PAPER_TABLE3_MS["rtn"].get(m)
        L.append(
            f"| {' = '.join([m] + any_r['aliases'])} | {_n(any_r['params'])} | "
            + " | ".join(cells)
            + f" | {_vs_naive(rs)} | {'' if pn is None else f'{pn} ms'} | {'' if pr is None else f'{pr} ms'} |"
        )
    return L


def _c_exact_rows(records) -> list[str]:
    """One row per model with a c-exact record: its network phase and step against c-taylor's and the naive's."""
    rows = []
    for plant in NOMINAL_MODELS:
        for m, rs, any_r in _model_rows(records, plant):
            ce, ct, nv = rs.get("c-exact"), rs.get("c-taylor"), rs.get("naive")
            if not ce or ce["status"] != "ok":
                continue
            ok = lambda r: r is not None and r["status"] == "ok"  # noqa: E731
            net = lambda r: r.get("network_c_us") if ok(r) else None  # noqa: E731
            cells = [
                f"{m} ({PLANT_LABEL[plant]})",
                _n(any_r["params"]),
                _fmt_us(net(ct)),
                _fmt_us(net(ce)),
                _fmt_ratio(net(ce) / net(ct)) if net(ct) and net(ce) else "",
                _fmt_us(ct["step_us"]) if ok(ct) else "",
                _fmt_us(ce["step_us"]),
                _fmt_ratio(ce["step_us"] / ct["step_us"]) if ok(ct) else "",
                f"{_fmt_us(nv['step_us'])} ({nv['variant']})" if ok(nv) else "",
                f"{ce['step_us'] / nv['step_us']:.3f}" if ok(nv) else "",
                f"{ce['max_du_vs_casadi']:.1e}" if ce.get("max_du_vs_casadi") is not None else "",
            ]
            rows.append("| " + " | ".join(cells) + " |")
    if not rows:
        return []
    return [
        "| model | params | c-taylor network (C) | c-exact network (C) | ratio | c-taylor step | c-exact step | ratio "
        "| naive step | c-exact / naive | max \\|Δu\\| c-exact vs casadi backend |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
        *rows,
    ]


def _phase_rows(records, plant: str) -> list[str]:
    L = [
        "| model | method | variant | steps | network | prepare | feedback | step | p90 step | Hz | loop step "
        "(network) | build s | max \\|Δu\\| | lin err | note |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|---|",
    ]
    rs = [r for r in records if r.get("plant") == plant]
    for r in sorted(
        rs, key=lambda r: (r["params"], METHODS.index(r["method"]) if r["method"] in METHODS else -1, r["variant"])
    ):
        if r["status"] != "ok":
            L.append(f"| {r['model']} | {r['method']} | {r['variant']} | | | | | | | | | | | | {r['reason']} |")
            continue
        du = f"{r['max_du_vs_ours']:.1e}" if r.get("max_du_vs_ours") is not None else ""
        lc = r.get("lin_check")
        le = f"{lc['x_next']:.0e} / {lc['A']:.0e} / {lc['B']:.0e}" if lc else ""
        note = []
        if r.get("failures"):
            note.append(f"{r['failures']} failed steps")
        if r.get("matmul_separate_us") is not None:
            note.append(
                f"bare matrix products {_fmt_us(r['matmul_fused_us'])} stacked, "
                f"{_fmt_us(r['matmul_separate_us'])} as two"
            )
        if r.get("network_vs_min") is not None:
            note.append(f"network / minimum {r['network_vs_min']:.2f}x (minimum {r['network_min_us']:.0f} µs)")
        if r.get("round_step_us") and len(r["round_step_us"]) > 1:
            note.append("round medians " + " / ".join(_fmt_us(v) for v in r["round_step_us"]))
        if r["variant"].startswith(MX):
            note.append(
                f"{r.get('c_mb', 0):.1f} MB of C; prepare/feedback from the nominal solver"
                + ("; stride-1 product" if r.get("stride1") else "; CasADi's product loops, as printed")
            )
        if r["method"] in C_NETWORK or r["variant"] == "casadi-backend":
            note.append(
                "network inside prepare"
                + (f" (alone: {_fmt_us(r['network_c_us'])})" if r.get("network_c_us") is not None else "")
            )
        if r.get("max_du_vs_casadi") is not None:
            note.append(f"max |Δu| from the casadi backend's {r['max_du_vs_casadi']:.1e}")
        loop = (
            f"{_fmt_us(r['loop_step_us'])} ({_fmt_us(r['loop_network_us'])})"
            if r.get("loop_step_us") is not None
            else ""
        )
        bs = "" if r.get("build_s") is None else f"{r['build_s']:.1f}"
        if r.get("build_cached") and r.get("build_s") is None:
            bs = "reused"
        if r.get("build_cpu_s") is not None:
            bs += f" ({r['build_cpu_s']:.0f} CPU)"
        if r.get("build_cached") and r.get("build_s") is not None:
            bs += " (reused)"
        L.append(
            f"| {r['model']} | {r['method']} | {r['variant']} | {r['steps']} | {_fmt_us(r['network_us'])} | "
            f"{_fmt_us(r['prepare_us'])} | {_fmt_us(r['feedback_us'])} | {_fmt_us(r['step_us'])} | "
            f"{_fmt_us(r['step_p90_us'])} | {_fmt_hz(r['hz'])} | {loop} | {bs} | {du} | {le} | "
            f"{'; '.join(note)} |"
        )
    return L


def render_markdown(report: dict, plot_name: str = "scaling.png") -> str:
    meta, records = report["meta"], report["records"]
    plants = [p for p in NOMINAL_MODELS if p in meta.get("plants", {})]
    pm = meta.get("plants", {})
    L = []
    L.append("# Control rate against network size (`nmpcgen bench scaling`)\n")
    kind = (
        "Quick run (`--quick`)" if meta["quick"] else "Run with selected models" if meta.get("custom") else "Full run"
    )
    setup = []
    if "double_integrator" in pm:
        d = pm["double_integrator"]
        setup.append(
            f"the **double integrator** of the paper's Table II (x = [p, v] world, u = commanded acceleration "
            f"in [{d['u_min'][0]:g}, {d['u_max'][0]:g}] m/s², p' = v, v' = u + g(v); residual {d['residual']})"
        )
    if "quadrotor" in pm:
        q = pm["quadrotor"]
        setup.append(
            f"the **quadrotor** of its Table III ({q['nx']} states, {q['nu']} normalised rotor thrusts; "
            f"residual {q['residual']}, v' += R(q) g(R(q)^T v))"
        )
    L.append(
        f"{kind} of {meta['date']}: {meta['cpu']}, "
        f"one core (cpu {meta['pinned_cpu']}, torch threads {meta['torch_threads']}), torch {meta['torch']}, "
        f"casadi {meta['casadi']}, {meta['gcc']}. Nominal models: "
        + " and ".join(setup)
        + f"; both NMPC with N = {meta['N']}, dt = {meta['dt']} s, RK4, the config's default weights. Residual "
        f"MLPs: tanh, untrained, output layer scaled by {meta['output_scale']:g} (non-zero, so that no code "
        f"generator folds the network away). Run time {meta['total_s']:.0f} s (building {meta['build_s']:.0f} s"
        + (
            f"; {meta['builds_cached']} of {meta['builds']} compiled artefacts reused from an earlier run in "
            "the same work folder"
            if meta.get("builds_cached")
            else ""
        )
        + "). "
        "**No GPU was available in this run**: every figure is CPU; the runtime's cuda path "
        "(`nmpcgen.load(..., device='cuda')`) exists but is untested here.\n"
    )
    lb, la = meta.get("loadavg_before_timing"), meta.get("loadavg_after_timing")
    if lb and la:
        L.append(
            f"The machine is shared (2 cores): 1-minute load average {lb[0]:.2f} before and {la[0]:.2f} after "
            "the timings.\n"
        )
    L.append(f"![control rate vs parameters]({plot_name})\n")

    if "double_integrator" in plants:
        L.append("## Table II: double integrator, control rate\n")
        L.append(
            "Median whole step (network + prepare + feedback) in µs and the control rate it allows (1 / step); "
            "`ours-torch/naive` and `c-taylor/naive` are the ratios of the rates. Paper columns: its Table II "
            "(same nominal model, N = 10, RK4, untrained MLPs; i7 laptop CPU, acados with HPIPM).\n"
        )
        L += _table2(records)
        L.append("")
    if "quadrotor" in plants:
        L.append("## Table III: quadrotor, optimisation time per step\n")
        L.append(
            "Median whole step; `ours-torch/naive` and `c-taylor/naive`: how many times longer the naive step "
            "takes. Paper columns: its Table III (the same networks' sizes on the quadrotor, one CPU core; its RTN times include the "
            "network on the CPU as well).\n"
        )
        L += _table3(records)
        L.append("")
    exact_rows = _c_exact_rows(records)
    if exact_rows:
        L.append("## c-exact against c-taylor and the exact-network naive\n")
        L.append(
            "c-exact evaluates the network (value and Jacobian) at the four RK4 stage points where c-taylor evaluates "
            "it (value, Jacobian, Hessians at the config's order; order 1 here) once per node: four times the network "
            "arithmetic, and the exact network's linearisation, like the naive solver's. `network (C)`: the network "
            "phase alone (µs); `naive`: the primary naive record (the casadi backend where it builds, else "
            "mx-codegen).\n"
        )
        L += exact_rows
        L.append("")

    L.append("## Targets\n")
    rows = []
    for t in report["targets"]:
        v = t["measured"]
        meas = "–" if v is None else (f"{v:.2f}x" if "x" in t["limit"] else f"{v:.1f} µs")
        res = "not measured" if t["ok"] is None else ("**met**" if t["ok"] else "**missed**")
        rows.append((t["target"], meas, t["limit"], res, t["note"]))
    L += table(["target", "measured", "limit", "result", "note"], rows, "lrlll")
    L.append("")

    L.append("## Largest model that still runs at 50 Hz and at 100 Hz (double integrator)\n")
    L.append(
        "Among the double-integrator models of this run (largest parameter count whose median step allows "
        "the rate; the paper: RTN still 39 Hz at 20x512).\n"
    )
    L.append("| method | 50 Hz | 100 Hz |")
    L.append("|---|---|---|")
    for meth, d in report["largest"].items():

        def cell(v):
            return "none" if v is None else f"{v['model']} ({_n(v['params'])} params, {_fmt_hz(v['hz'])} Hz)"

        L.append(f"| {meth} | {cell(d['50'])} | {cell(d['100'])} |")
    L.append("")

    L.append("## Per-phase medians\n")
    L.append(
        "µs; `steps`: counted steps (naive mx-codegen: timed calls of the linearisation); `loop step (network)`: "
        "medians of the flight with the plant computed between the steps; `build`: gcc wall seconds (naive "
        "mx-codegen: and CPU seconds; reused builds keep the time of their first compile); `max |Δu|`: "
        "largest difference of the commands from ours-torch's "
        "on the same closed loop; `lin err`: naive mx-codegen's x_next / A / B against a float64 RK4 of the exact "
        "network and its central differences.\n"
    )
    for p in plants:
        L.append(f"### {PLANT_LABEL[p].capitalize()}\n")
        L += _phase_rows(records, p)
        L.append("")

    L.append("## What is timed\n")
    L.append(
        "- **ours-torch** (backend `taylor`): wall time of `prepare()` + `feedback(x0)` through the Python "
        "runtime: the batched torch linearizer (float32, one thread; `network`), the C QP preparation "
        "(`prepare`) and the QP solve (`feedback`)."
    )
    L.append(
        "- **c-taylor**: the same calls; the generated C computes the MLP's Taylor slots inside `prepare`. "
        "**c-exact**: the same, with the MLP's value and Jacobian at all four RK4 stage points (four batched "
        "evaluations) and the exact network's linearisation. Their network phase alone (`network (C)` below) "
        "is `<name>_nmpc_network`, the first part of `prepare_finish`, called back to back at the replay's "
        "iterate after every round (median of the rounds' medians)."
    )
    L.append(
        "- **naive, casadi-backend**: a complete solver whose RK4 stages contain the exact network, printed "
        "as straight-line C; the exact network's linearisation is part of `prepare`."
    )
    L.append(
        "- **naive, mx-codegen** (networks the casadi backend refuses, and for comparison the others): RK4 with "
        "the exact MLP (`to_casadi` on MX symbols) and `ca.jacobian` w.r.t. x and u, mapped serially over the "
        "N nodes, printed by `casadi.CodeGenerator` (its network products are matrix-vector products, one per "
        "layer, RK4 stage and derivative direction), with the loops of CasADi's dense product helper "
        "`casadi_mtimes_dense` interchanged so that the inner loop runs along a column (stride 1; every output "
        "still sums its terms in the same order, so the results are bitwise the same: `outputs_sha256` in the "
        "JSON), compiled with "
        f"`gcc {' '.join(meta['naive_cflags'])}` with a C "
        "harness that calls it back to back at a fixed iterate of the closed loop (`network` column: the median "
        "of the calls' thread CPU time, `CLOCK_THREAD_CPUTIME_ID`, since a call of milliseconds spans scheduler "
        "slices on a shared core; their wall-time median is `network_wall_us` in the JSON). The QP part is "
        "the median prepare and feedback of the nominal solver of the same nominal model on the same closed "
        "loop, measured in this run; `step` = linearisation + nominal step. The nominal prepare re-linearises "
        "the nominal model (a few µs), so this slightly overstates the naive step. A size whose compile needs "
        f"more than {NAIVE_COMPILE_LIMIT_S:.0f} s of CPU time (`ulimit -t`) is reported as not run."
    )
    L.append(
        f"- Closed loop, both nominal models: a {CIRCLE['radius']} m circle at {CIRCLE['height']} m height (period "
        f"{CIRCLE['period']:.0f} s; reference = the model's rest state with the circle's position and world velocity, "
        f"and its rest input: zero acceleration, or level attitude and hover thrust) from rest {START_DROP} m "
        "below its start; plant = the nominal model + the exact network (float64), RK4 over one node step "
        "(the quadrotor's quaternion renormalised), `shift()` after every step. Each solver flies it once with "
        "the plant computed between the steps (`loop step` column), then replays the same steps back to back "
        "from the recorded states (identical commands: the solvers are deterministic) in "
        f"{meta['settings']['rounds']} rounds of {meta['settings']['steps']} counted steps, interleaved across "
        f"all solvers of both models, after {meta['settings']['warmup']} warm-up steps, every round followed by "
        f"its share (1/{meta['settings']['rounds']}) of the naive linearisations' timed calls; the replay's "
        "medians are the reported figures (the 5x128 target: the median of the rounds' ratios)."
    )
    L.append(
        f"- Minimal arithmetic of the network phase: N (1 + min(n_in, n_out)) = {meta['N'] * 4} rows through "
        f"every weight matrix, 2 flops per weight and row, at {meta['mm_rate_gflops']:.1f} GFLOP/s: the best "
        f"single-thread float32 `torch.mm` of a ({MM_ROWS} x {MM_WIDTH}) by ({MM_WIDTH} x {MM_WIDTH}) block, "
        "measured before every replay round (rounds: "
        + " / ".join(f"{v:.1f}" for v in meta["mm_rate_rounds_gflops"])
        + f" GFLOP/s; the median is shown; before and after all timings {meta['mm_rate_before_gflops']:.1f} and "
        f"{meta['mm_rate_after_gflops']:.1f}). The ratio is taken per round, network median against that "
        "round's rate, and its median reported."
    )
    L.append("")
    L.append("## Notes\n")
    L.append(
        "- The paper's columns are for orientation, not a like-for-like comparison: other machine (an i7 "
        "laptop), other QP solver (acados with HPIPM there, nmpcgen's own condensed dual active-set solver "
        "here) and other code generation. Compare the ratios and the trends with network size."
    )
    L.append(
        "- 5x128 (Table II, double integrator) and N-5-128 (Table III, quadrotor) have the same architecture "
        "but different nominal models; they are built and timed separately. The network phase of ours-torch "
        "is the same computation on both (3 -> 3 networks, N = 10), the QP parts differ (6 states and 3 "
        "inputs against 13 and 4)."
    )
    L.append(
        f"- c-taylor is skipped above {_n(C_TAYLOR_MAX_PARAMS)} parameters: it writes every weight into the C "
        "as a literal, so the source and gcc's time on it grow with the network. It computes in the model's "
        "precision (float here): all nodes' value and tangent rows go through each weight matrix as one "
        "register-blocked product (gcc vectorises it; with AVX-512, 10 rows by 2 vectors of accumulators), the activations over "
        "whole rows, tanh as a rational function."
    )
    L.append(
        "- Timing models have a tiny but non-zero output layer, so neither CasADi nor gcc can fold the network "
        "away; the naive linearisation is checked against an independent float64 RK4 (`lin err`)."
    )
    casadi_order = [r for r in records if r["variant"] == MX_CASADI and r["status"] == "ok"]
    if casadi_order:
        cmp = []
        for r in casadi_order:
            f = find(records, r["model"], "naive", MX, plant=r["plant"])
            if f and f["status"] == "ok":
                same = (
                    "bitwise the same outputs"
                    if f.get("outputs_sha256") == r.get("outputs_sha256")
                    else "**different outputs**"
                )
                cmp.append(
                    f"{r['model']} ({PLANT_LABEL[r['plant']]}): {_fmt_time(r['network_us'])} as printed "
                    f"against {_fmt_time(f['network_us'])} with the stride-1 loops, {same}"
                )
        L.append(
            "- Naive loop order: gcc -O3 interchanges the loops of CasADi's `casadi_mtimes_dense` itself in some "
            "generated files and not in others (with gcc 12 here: in the quadrotor's, not in the double "
            "integrator's), so as printed the naive figures would hang on a compiler heuristic; the naive rows "
            "use the interchanged (stride-1) loops, the stronger baseline. The variant "
            "`mx-codegen, CasADi loop order` times the C exactly as CasADi prints it (thread CPU time): "
            + "; ".join(cmp)
            + "."
        )
    L.append(
        "- Naive build: the harness links the CasADi C into one executable. A plain `-fPIC -shared` build of "
        "the same C (the way `casadi.external` loads it) ran several times slower in a spot check, because "
        "CasADi's generated helpers (`casadi_mtimes_dense`, ...) are not `static` and `-fPIC` keeps gcc from "
        "inlining them (semantic interposition; `-fno-semantic-interposition` restores the speed). The figures "
        "here are the fast build's, so the naive baseline is not handicapped."
    )
    probe = meta.get("idle_probe")
    if probe:
        L.append(
            f"- Cache and idle sensitivity: the `loop step` column has the plant's numpy/torch code run between "
            f"the steps, the replay does not; the torch phase is sensitive to such code and to idle gaps. On "
            f"this VM the network phase of {probe['model']} ({PLANT_LABEL.get(probe.get('plant'), '')}) took "
            f"{probe['back_to_back_us']:.0f} µs back to back and {probe['after_sleep_us']:.0f} µs after a "
            f"{probe['sleep_us']:.0f} µs sleep (measured in this run): a controller that idles between its "
            "periods sees figures nearer the loop column."
        )
    L.append(
        "- The machine is shared (2 cores); the timings run on the core that was idlest when they began, and "
        "medians over interleaved rounds damp, but do not remove, interference from other processes. Python's "
        "garbage collector is off while timing (as in `timeit`)."
    )
    L.append("")
    return "\n".join(L)


def write_plot(report: dict, path: Path) -> None:
    """Log-log control rate against parameters per method and nominal model (like the paper's
    Fig. 3): the double integrator solid, the quadrotor dashed, the paper's Table II hollow."""
    plt = pyplot()

    recs = report["records"]
    fig, ax = plt.subplots(figsize=(10.5, 5.8))
    styles = {"ours-torch": ("C0", "o"), "c-taylor": ("C2", "s"), "c-exact": ("C1", "D"), "naive": ("C3", "^")}
    lines = {"double_integrator": ("-", 1.8), "quadrotor": ("--", 1.0)}
    short = {"double_integrator": "double int.", "quadrotor": "quadrotor"}
    for plant in NOMINAL_MODELS:
        ls, lw = lines[plant]
        for meth in METHODS:
            rs = [
                find(recs, r["model"], meth, plant=plant)
                for r in recs
                if r["method"] == meth and r.get("plant") == plant
            ]
            rs = sorted({id(r): r for r in rs if r and r["status"] == "ok"}.values(), key=lambda r: r["params"])
            if rs:
                c, mk = styles[meth]
                ax.plot(
                    [r["params"] for r in rs],
                    [r["hz"] for r in rs],
                    marker=mk,
                    color=c,
                    ls=ls,
                    lw=lw,
                    ms=6 if plant == "double_integrator" else 4,
                    label=f"{meth}, {short[plant]}",
                )
        nom = find(recs, NOMINAL, NOMINAL, plant=plant)
        if nom and nom["status"] == "ok":
            ax.axhline(
                nom["hz"],
                color="grey",
                ls=":" if plant == "double_integrator" else "-.",
                lw=1,
                label=f"nominal solver, {short[plant]} ({nom['hz']:.0f} Hz)",
            )
    spec = {m.name: m for m in NETWORKS}
    for key, (c, mk) in (("naive", ("C3", "^")), ("rtn", ("C0", "o"))):
        pts = [(spec[k].params, v) for k, v in PAPER_TABLE2_HZ[key].items() if k in spec]
        if pts:
            ax.scatter(
                *zip(*pts),
                facecolors="none",
                edgecolors=c,
                marker=mk,
                s=70,
                label=f"paper Table II {'naive' if key == 'naive' else 'RTN'} (double integrator)",
            )
    ax.set_xscale("log")
    ax.set_yscale("log")
    x_right = ax.get_xlim()[1]
    for hz in (50, 100):
        ax.axhline(hz, color="k", ls="--", lw=0.8)
        ax.text(x_right / 1.15, hz * 1.06, f"{hz} Hz", fontsize=8, ha="right")
    ax.set_xlabel("network parameters")
    ax.set_ylabel("control rate [Hz] (1 / median step)")
    ax.set_title(
        "NMPC with residual MLPs, N = 10, RK4, one CPU core" + (" (quick run)" if report["meta"]["quick"] else "")
    )
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8, loc="center left", bbox_to_anchor=(1.01, 0.5))
    fig.tight_layout()
    save_figure(fig, path)
