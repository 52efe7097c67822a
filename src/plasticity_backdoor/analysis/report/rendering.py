"""``Table``: rows of cells with a title, written as Markdown, LaTeX, CSV and HTML (verdicts coloured,
long cells and rows without our runs folded). Every table of the report, the claims' included, is
one, so the formats stay alike.
"""

from __future__ import annotations

import csv
import html
import io


class Table:
    """Rows of cells with a title; renders to Markdown, LaTeX, CSV and HTML."""

    def __init__(self, name: str, title: str, header: list[str], rows: list[list[str]], note: str = "") -> None:
        self.name, self.title, self.header, self.rows, self.note = name, title, header, rows, note

    def markdown(self) -> str:
        out = [f"### {self.title}", ""]
        if self.note:
            out += [self.note, ""]
        out += ["| " + " | ".join(self.header) + " |", "|" + " --- |" * len(self.header)]
        out += ["| " + " | ".join(r) + " |" for r in self.rows]
        return "\n".join(out) + "\n"

    def latex(self) -> str:
        esc = lambda s: s.replace("&", r"\&").replace("%", r"\%").replace("_", r"\_").replace("±", r"$\pm$")
        out = [r"\begin{table}[h]", r"\centering", rf"\caption{{{esc(self.title)}}}",
               r"\begin{tabular}{" + "l" * len(self.header) + "}", r"\hline",
               " & ".join(esc(h) for h in self.header) + r" \\ \hline"]
        out += [" & ".join(esc(c) for c in r) + r" \\" for r in self.rows]
        out += [r"\hline", r"\end{tabular}", r"\end{table}"]
        return "\n".join(out) + "\n"

    def csv(self) -> str:
        buf = io.StringIO()
        w = csv.writer(buf)
        w.writerow(self.header)
        w.writerows(self.rows)
        return buf.getvalue()

    def _empty(self, row: list[str]) -> bool:
        """A row with none of our data (the paper's value alone): folded away in the HTML."""
        if "n" in self.header:
            return row[self.header.index("n")] in ("0", "—")
        ours = [i for i, h in enumerate(self.header) if "ours" in h]
        return bool(ours) and all(row[i] == "—" for i in ours)

    def html(self) -> str:
        head = "".join(f"<th>{html.escape(h)}</th>" for h in self.header)

        def cell(c: str) -> str:
            cls = (VERDICT_CLASS.get(c) or ("open" if c.startswith("inconclusive (needs") else "")
                   or ("up" if c.endswith(" ▲") else "down" if c.endswith(" ▼") else ""))
            text = html.escape(c)
            if len(c) > LONG_CELL:  # a list (claim 8's misses): its opening, the rest one click away
                cut = c.rfind(";", 0, LONG_CELL // 2) + 1 or LONG_CELL // 2
                text = f"<details><summary>{html.escape(c[:cut])} …</summary>{html.escape(c[cut:])}</details>"
            return f"<td class='{cls}'>{text}</td>" if cls else f"<td>{text}</td>"

        full = [r for r in self.rows if not self._empty(r)]
        empty = [r for r in self.rows if self._empty(r)]
        body = "".join("<tr>" + "".join(cell(c) for c in r) + "</tr>" for r in full)
        note = f"<p>{html.escape(self.note)}</p>" if self.note else ""
        table = f"<table><tr>{head}</tr>{body}</table>" if full else ""
        folded = ""
        if empty:
            rows = "".join("<tr>" + "".join(cell(c) for c in r) + "</tr>" for r in empty)
            folded = (f"<details><summary>{len(empty)} rows without our runs (the paper's values alone)</summary>"
                      f"<table><tr>{head}</tr>{rows}</table></details>")
        return f"<h3 id='{self.name}'>{html.escape(self.title)}</h3>{note}{table}{folded}"


LONG_CELL = 300  # characters; a longer cell folds in the HTML
VERDICT_CLASS = {"reproduced": "ok", "direction only": "part", "not reproduced": "bad", "inconclusive": "open",
                 "firm null": "null"}
