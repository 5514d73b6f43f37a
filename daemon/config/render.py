"""Writing the schema out: every key as rows, as a TOML file with each key's meaning and unit
as a comment (`config.toml` is rendered so), and as the README's configuration table.

`python -m daemon.config` (`main`) rewrites config.toml and that table at the repository root.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path
from typing import Any, get_type_hints

from daemon.config.schema import Config, toml_name, type_name


def schema_rows(cfg: Config | None = None) -> list[tuple[str, str, str, str, str]]:
    """(key, type, value, unit, doc) for every key, in file order; the value is `cfg`'s
    (default: the embedded default, which feeds the README table), as TOML."""
    rows: list[tuple[str, str, str, str, str]] = []

    def walk(cls: type, obj: Any, prefix: str) -> None:
        hints = get_type_hints(cls)
        for f in dataclasses.fields(cls):
            if f.metadata.get("internal"):
                continue
            key = f"{prefix}.{toml_name(f.name)}" if prefix else toml_name(f.name)
            tp = hints[f.name]
            value = getattr(obj, f.name)
            if dataclasses.is_dataclass(tp):
                walk(tp, value, key)
                continue
            rows.append((key, type_name(tp).split(" ", 1)[1], _toml_value(value),
                         f.metadata.get("unit", ""), f.metadata.get("doc", "")))

    walk(Config, cfg if cfg is not None else Config(), "")
    return rows


def _toml_string(v: str) -> str:
    # A TOML basic string: backslash, quote and control characters must be escaped.
    out = []
    for ch in v:
        if ch in ('"', "\\"):
            out.append("\\" + ch)
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04X}")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return _toml_string(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return repr(v)


def markdown_table() -> str:
    """The README's configuration reference, generated so that it cannot drift."""
    lines = ["| key | type | default | unit | meaning |", "|---|---|---|---|---|"]
    for key, tp, default, unit, doc in schema_rows():
        doc = doc.replace("|", "\\|")  # a literal |EMG| must not split the table's cells
        lines.append(f"| `{key}` | {tp} | `{default}` | {unit} | {doc} |")
    return "\n".join(lines)


def dump_toml(cfg: Config, header: Sequence[str] = ()) -> str:
    """Every key of `cfg` as a TOML file, each with its meaning and unit as a comment;
    `load()` reads it back to an equal `Config`. `header` lines become leading comments."""
    lines = [f"# {h}" if h else "#" for h in header]
    if lines:
        lines.append("")
    # One block per table, in the order tables first appear: a table whose keys were split
    # around a sub-table would otherwise be declared twice, which TOML forbids.
    tables: dict[str, list[str]] = {}
    for key, _tp, value, unit, doc in schema_rows(cfg):
        table, name = key.rsplit(".", 1)
        tables.setdefault(table, []).append(f"{name} = {value}  # {doc}"
                                            + (f" [{unit}]" if unit else ""))
    for i, (table, entries) in enumerate(tables.items()):
        if i:
            lines.append("")
        lines += [f"[{table}]", *entries]
    return "\n".join(lines) + "\n"


def render_toml() -> str:
    """`config.toml` as shipped: every key at its default, with its meaning and unit."""
    return dump_toml(Config(), [
        "bento-lfd configuration: the embedded default (simulated devices).",
        "Every key with its unit and meaning is listed in README.md (Configuration).",
        "A file passed with --config is laid over these defaults table by table."])


def _write_docs(root: Path) -> None:
    """Regenerate config.toml and the README's configuration table from the schema."""
    (root / "config.toml").write_text(render_toml(), encoding="utf-8")
    readme = root / "README.md"
    text = readme.read_text(encoding="utf-8")
    start, end = "<!-- config-table:start -->", "<!-- config-table:end -->"
    i, j = text.index(start) + len(start), text.index(end)
    readme.write_text(text[:i] + "\n" + markdown_table() + "\n" + text[j:], encoding="utf-8")


def main() -> None:
    """`python -m daemon.config`, from the repository root."""
    _write_docs(Path.cwd())


__all__ = ["dump_toml", "main", "markdown_table", "render_toml", "schema_rows"]
