"""Text tables of the reports: Markdown and HTML from one list of rows."""

from __future__ import annotations

import html


def markdown(table: list[list[str]]) -> str:
    """``table[0]`` the header, the rest rows, as a Markdown table."""
    head, *body = table
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(r) + " |" for r in body]
    return "\n".join(lines)


def html_table(table: list[list[str]]) -> str:
    head, *body = table
    h = "".join(f"<th>{html.escape(c)}</th>" for c in head)
    b = "".join("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>" for r in body)
    return f"<table><thead><tr>{h}</tr></thead><tbody>{b}</tbody></table>"
