"""Numbers the papers report (``reported.yaml``), each with its source, rendered as labelled
reference tables; they are shown beside reproduced numbers and never ranked with them."""
from __future__ import annotations

from importlib import resources

import pandas as pd
import yaml

__all__ = ["reported_tables", "reported_table", "render_reported"]


def reported_tables() -> dict[str, dict]:
    """Every reported table by name: ``source``, ``unit``, ``columns``, ``rows``."""
    text = (resources.files("avatarbench.leaderboard") / "reported.yaml").read_text()
    tables = yaml.safe_load(text)
    for name, t in tables.items():
        for row, values in t["rows"].items():
            if len(values) != len(t["columns"]):
                raise ValueError(f"reported.yaml {name}/{row}: {len(values)} values for {len(t['columns'])} columns")
    return tables


def reported_table(name: str) -> pd.DataFrame:
    """One reported table as a DataFrame (rows: methods, columns as printed)."""
    tables = reported_tables()
    if name not in tables:
        raise KeyError(f"unknown reported table {name!r}; known: {', '.join(tables)}")
    t = tables[name]
    return pd.DataFrame.from_dict(t["rows"], orient="index", columns=t["columns"])


def render_reported(name: str, fmt: str = "md") -> str:
    """A reported table, labelled with its source, in Markdown, LaTeX, HTML or CSV."""
    t = reported_tables()[name]
    df = reported_table(name).rename_axis("method (reported)")
    title = f"Reported in the paper: {t['source']} [{t['unit']}]"
    if fmt == "csv":
        return df.to_csv()
    if fmt == "tex":
        return df.to_latex(caption=title, label=f"tab:reported-{name}", float_format="%.2f")
    if fmt == "html":
        import html

        return df.to_html(border=0, classes="reported", float_format=lambda x: f"{x:.2f}").replace(
            ">", f"><caption>{html.escape(title)}</caption>", 1)
    lines = [f"**{title}**", "", "| " + " | ".join([df.index.name, *df.columns]) + " |", "|" + "---|" * (len(df.columns) + 1)]
    lines += ["| " + " | ".join([str(i), *(f"{v:.2f}" for v in row)]) + " |" for i, row in zip(df.index, df.to_numpy())]
    return "\n".join(lines) + "\n"
