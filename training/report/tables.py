"""The paper's Tables I and II beside ours, as Markdown (report.md) and plain text (the terminal).

The paper's numbers are transcribed from its Table I (free space, markers 3-5, mm) and Table II
(RMSE in mm per load condition). Ours come from report.json (`training.evaluate`): each model
against the labels (as the paper measures) and against the simulator's truth.
"""

from __future__ import annotations

MODEL_NAMES = {"tfe": "TFE-Net", "sfe": "SFE-Net", "ff": "FF-Net", "stnet": "ST-Net", "esn": "ESN",
               "mossnet": "MoSSNet"}
TABLE1_MODELS = ("tfe", "sfe", "ff", "stnet")
TABLE2_MODELS = ("esn", "mossnet", "stnet")
LOADS = ("free", "fe1", "fe2", "fe3")
LOAD_NAMES = {"free": "Free-Space", "fe1": "External Load Fe1", "fe2": "External Load Fe2",
              "fe3": "External Load Fe3"}

# Table I: coordinate -> model -> (RMSE, Max), mm
PAPER_TABLE1: dict[str, dict[str, tuple[float, float]]] = {
    "x3": {"tfe": (0.04, 0.12), "sfe": (0.05, 0.20), "ff": (0.03, 0.09), "stnet": (0.03, 0.07)},
    "y3": {"tfe": (0.10, 0.25), "sfe": (0.48, 1.30), "ff": (0.05, 0.15), "stnet": (0.04, 0.12)},
    "z3": {"tfe": (0.05, 0.13), "sfe": (0.08, 0.23), "ff": (0.05, 0.14), "stnet": (0.05, 0.13)},
    "x4": {"tfe": (0.18, 0.44), "sfe": (0.23, 0.72), "ff": (0.08, 0.25), "stnet": (0.05, 0.11)},
    "y4": {"tfe": (0.30, 0.61), "sfe": (1.18, 3.10), "ff": (0.14, 0.42), "stnet": (0.08, 0.24)},
    "z4": {"tfe": (0.08, 0.21), "sfe": (0.15, 0.36), "ff": (0.05, 0.16), "stnet": (0.04, 0.12)},
    "x5": {"tfe": (0.45, 0.99), "sfe": (0.59, 1.42), "ff": (0.20, 0.58), "stnet": (0.10, 0.33)},
    "y5": {"tfe": (0.54, 1.02), "sfe": (1.86, 4.70), "ff": (0.27, 0.73), "stnet": (0.17, 0.71)},
    "z5": {"tfe": (0.09, 0.27), "sfe": (0.11, 0.32), "ff": (0.05, 0.24), "stnet": (0.04, 0.13)},
    "overall": {"tfe": (0.269, 1.02), "sfe": (0.78, 4.70), "ff": (0.13, 0.73), "stnet": (0.08, 0.71)},
}
# Table II: load -> model -> RMSE, mm
PAPER_TABLE2: dict[str, dict[str, float]] = {
    "free": {"esn": 0.31, "mossnet": 0.78, "stnet": 0.08},
    "fe1": {"esn": 0.79, "mossnet": 0.85, "stnet": 0.49},
    "fe2": {"esn": 0.63, "mossnet": 0.82, "stnet": 0.15},
    "fe3": {"esn": 0.12, "mossnet": 0.21, "stnet": 0.04},
}


def _f(v, digits: int = 3) -> str:
    return "-" if v is None else f"{v:.{digits}f}"


def model_label(entry: dict) -> str:
    return MODEL_NAMES.get(entry["model"], entry["model"]) + (f" [{entry['name']}]" if entry.get("duplicate") else "")


def table1_rows(report: dict, stat: str) -> tuple[list[str], list[list[str]]]:
    """Rows of Table I for `stat` ('rmse_mm' or 'max_mm'): per model ours (labels), ours (truth), paper."""
    entries = [e for e in report["main"] if e["table1"]["label"]["n"]]
    coords: list[str] = []
    for e in entries:
        for c in e["table1"]["label"]["per_coord"]:
            if c not in coords:
                coords.append(c)
    head = ["mm"]
    for e in entries:
        head += [f"{model_label(e)} labels", f"{model_label(e)} truth", f"{model_label(e)} paper"]
    idx = 0 if stat == "rmse_mm" else 1
    rows = []
    for c in coords + ["overall"]:
        row = [c if c != "overall" else "Overall"]
        for e in entries:
            for ref in ("label", "truth"):
                t = e["table1"].get(ref)
                if not t or not t.get("n"):
                    row.append("-")
                elif c == "overall":
                    row.append(_f(t["overall"][stat]))
                else:
                    row.append(_f(t["per_coord"].get(c, {}).get(stat)))
            paper = PAPER_TABLE1.get(c, {}).get(e["model"])
            row.append(_f(paper[idx], 2 if c != "overall" else 3) if paper else "")
        rows.append(row)
    return head, rows


def table2_rows(report: dict) -> tuple[list[str], list[list[str]]]:
    """Rows of Table II: per load, per model RMSE against labels / truth, and the paper's."""
    entries = report["main"]
    loads = [l for l in LOADS if any(l in e["table2"]["label"] for e in entries)]
    loads += sorted({l for e in entries for l in e["table2"]["label"]} - set(loads))
    head = ["Condition"]
    for e in entries:
        head += [f"{model_label(e)} labels", f"{model_label(e)} truth", f"{model_label(e)} paper"]
    rows = []
    for load in loads:
        row = [LOAD_NAMES.get(load, load)]
        for e in entries:
            for ref in ("label", "truth"):
                v = (e["table2"].get(ref) or {}).get(load, {}).get("rmse_mm")
                row.append(_f(v))
            p = PAPER_TABLE2.get(load, {}).get(e["model"])
            row.append(_f(p, 2) if p is not None else "")
        rows.append(row)
    return head, rows


def markdown(head: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join("---" if i == 0 else "---:" for i in range(len(head))) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def text(head: list[str], rows: list[list[str]]) -> str:
    widths = [max(len(str(x)) for x in col) for col in zip(head, *rows)]
    fmt = lambda r: "  ".join(str(x).ljust(w) if i == 0 else str(x).rjust(w) for i, (x, w) in enumerate(zip(r, widths)))
    return "\n".join([fmt(head), "  ".join("-" * w for w in widths)] + [fmt(r) for r in rows])


def unseen_rows(report: dict) -> tuple[list[str], list[list[str]]]:
    head = ["model", "run", "held-out load", "RMSE labels", "RMSE truth", "seen in training: RMSE labels"]
    rows = []
    for u in report.get("unseen_load", []):
        rows.append([MODEL_NAMES.get(u["model"], u["model"]), u["name"], u["load"], _f(u["rmse_label_mm"]),
                     _f(u.get("rmse_truth_mm")), _f(u.get("seen_rmse_label_mm"))])
    return head, rows


def split_rows(report: dict) -> tuple[list[str], list[list[str]]]:
    head = ["model", "RMSE random split", "RMSE blocked split", "random / blocked"]
    rows = []
    for c in report.get("split_comparison", []):
        ratio = c["random_rmse_mm"] / c["blocked_rmse_mm"] if c["blocked_rmse_mm"] else None
        rows.append([MODEL_NAMES.get(c["model"], c["model"]), _f(c["random_rmse_mm"]), _f(c["blocked_rmse_mm"]),
                     _f(ratio, 2)])
    return head, rows
