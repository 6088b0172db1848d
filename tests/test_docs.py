"""The documentation stays true to the code: every command and option of the ``shapeminer`` console script is
in docs/commands.md, every setting in docs/settings.md, every relative link in README.md and docs/*.md
resolves (file and heading), and the README stays short with its two one-line commands."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import typer

from miner_core.settings import Settings

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
README = ROOT / "README.md"
MAX_README_LINES = 80
PAGES = sorted([README, *DOCS.glob("*.md")])
# Files of other owners that still cite the old DESIGN.md (one-word edits pending); none may be added.
DESIGN_CITATIONS_PENDING: set[str] = set()


def _commands() -> list[tuple[str, Any]]:
    """Every command and sub-command of the console script (``flows.cli:main``: the library's app plus
    ``mine`` and ``demo``) as (path, click command), e.g. ``("models fetch", ...)``."""
    from flows.cli import app

    found: list[tuple[str, Any]] = []

    def walk(group: Any, prefix: list[str]) -> None:
        for name, cmd in sorted(group.commands.items()):
            path = [*prefix, name]
            found.append((" ".join(path), cmd))
            if isinstance(getattr(cmd, "commands", None), dict):  # a group (typer vendors its own click)
                walk(cmd, path)

    walk(typer.main.get_command(app), [])
    return found


def _mentions(text: str, path: str) -> bool:
    """Whether ``shapeminer <path>`` occurs in ``text`` as a whole command (``runs`` is not ``runsx``)."""
    return re.search(rf"shapeminer {re.escape(path)}(?![\w-])", text) is not None


def _table_rows(text: str) -> list[list[str]]:
    """The cells of every Markdown table row of ``text`` (header and separator rows included)."""
    rows = []
    for line in text.splitlines():
        if line.startswith("|"):
            rows.append([c.strip() for c in re.split(r"(?<!\\)\|", line.strip().strip("|"))])
    return rows


def _outside_code(text: str) -> str:
    """``text`` without fenced code blocks and inline code spans (no links or headings live there)."""
    text = re.sub(r"^```.*?^```", "", text, flags=re.MULTILINE | re.DOTALL)
    return re.sub(r"`[^`\n]*`", "", text)


def _slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces to hyphens."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def _anchors(page: Path) -> set[str]:
    """Every heading anchor of ``page`` (repeated headings get GitHub's ``-1``, ``-2`` suffixes)."""
    seen: dict[str, int] = {}
    out = set()
    text = re.sub(r"^```.*?^```", "", page.read_text(), flags=re.MULTILINE | re.DOTALL)
    for m in re.finditer(r"^#{1,6}\s+(.+?)\s*$", text, flags=re.MULTILINE):
        s = _slug(m.group(1))
        n = seen.get(s, 0)
        out.add(s if n == 0 else f"{s}-{n}")
        seen[s] = n + 1
    return out


def test_the_walk_finds_the_console_script() -> None:
    paths = {p for p, _ in _commands()}
    assert {"demo", "mine", "synth", "models fetch", "shapes export", "db upgrade", "store gc"} <= paths
    assert len(paths) >= 25


def test_every_command_is_documented() -> None:
    text = (DOCS / "commands.md").read_text()
    missing = [path for path, _ in _commands() if not _mentions(text, path)]
    assert not missing, f"docs/commands.md lacks: {', '.join('shapeminer ' + p for p in missing)}"


def test_every_option_is_documented_with_its_command() -> None:
    """Each leaf command's options are on the lines that document that command (its table row)."""
    lines = (DOCS / "commands.md").read_text().splitlines()
    missing = []
    for path, cmd in _commands():
        if isinstance(getattr(cmd, "commands", None), dict):
            continue
        mine = "\n".join(line for line in lines if _mentions(line, path))
        for p in cmd.params:
            names = [o for o in (*p.opts, *p.secondary_opts) if o.startswith("--")]
            if names and not any(re.search(rf"{re.escape(o)}(?![\w-])", mine) for o in names):
                missing.append(f"shapeminer {path} {names[0]}")
    assert not missing, f"docs/commands.md lacks: {', '.join(missing)}"


def test_documented_commands_exist() -> None:
    """No row documents a command that is gone (first cell of every table row of docs/commands.md)."""
    cmds = dict(_commands())
    stale = []
    for row in _table_rows((DOCS / "commands.md").read_text()):
        m = re.match(r"`shapeminer ([a-z][\w-]*)(?: ([a-z][\w-]*))?", row[0])
        if m is None:
            continue
        top, sub = m.groups()
        if top not in cmds:
            stale.append(top)
        elif isinstance(getattr(cmds[top], "commands", None), dict) and f"{top} {sub}" not in cmds:
            stale.append(f"{top} {sub}")
    assert not stale, f"docs/commands.md documents missing commands: {stale}"


def test_every_setting_has_its_row() -> None:
    """Every field of the settings model is named in the first cell of a row of docs/settings.md."""
    first_cells = "\n".join(row[0] for row in _table_rows((DOCS / "settings.md").read_text()))
    missing = [
        f"SHAPEMINER_{name.upper()}"
        for name in Settings.model_fields
        if not re.search(rf"SHAPEMINER_{name.upper()}(?![A-Z0-9_])", first_cells)
    ]
    assert not missing, f"docs/settings.md lacks: {', '.join(missing)}"


def test_the_settings_table_holds_only_settings() -> None:
    """The main table (before the first ``##`` section) names no variable that is not a field."""
    text = (DOCS / "settings.md").read_text()
    main = text.split("\n## ", 1)[0]
    fields = {f"SHAPEMINER_{n.upper()}" for n in Settings.model_fields}
    named = {v for row in _table_rows(main) for v in re.findall(r"SHAPEMINER_[A-Z0-9_]+", row[0])}
    assert named, "no settings table found"
    assert named <= fields, f"not settings: {sorted(named - fields)}"


def test_relative_links_resolve() -> None:
    broken = []
    for page in PAGES:
        for target in re.findall(r"\[[^\]]*\]\(([^)\s]+)\)", _outside_code(page.read_text())):
            if re.match(r"[a-z][a-z0-9+.-]*:", target):  # https:, mailto:
                continue
            file, _, anchor = target.partition("#")
            dest = (page.parent / file).resolve() if file else page
            if not dest.exists():
                broken.append(f"{page.relative_to(ROOT)}: {target} (no such file)")
            elif anchor and dest.suffix == ".md" and anchor not in _anchors(dest):
                broken.append(f"{page.relative_to(ROOT)}: {target} (no such heading)")
    assert not broken, "\n".join(broken)


def test_readme_is_short_with_the_two_commands() -> None:
    text = README.read_text()
    assert len(text.splitlines()) <= MAX_README_LINES, "the reference belongs in docs/"
    block = "\n".join(re.findall(r"^```bash\n(.*?)^```", text, flags=re.MULTILINE | re.DOTALL))
    commands = [line.split("#")[0].strip() for line in block.splitlines()]
    assert "make demo" in commands and "make test" in commands
    makefile = (ROOT / "Makefile").read_text()
    assert re.search(r"^demo:.*\n\t\$\(BIN\)/shapeminer demo$", makefile, flags=re.MULTILINE)
    assert re.search(r"^test:.*\n\t.*\$\(BIN\)/pytest -q\b", makefile, flags=re.MULTILINE)
    assert re.search(r"^make test ", (ROOT / ".ci" / "run").read_text(), flags=re.MULTILINE)  # CI: the same


def test_readme_links_every_docs_page() -> None:
    linked = {
        (README.parent / t.partition("#")[0]).resolve() for t in re.findall(r"\]\(([^)\s]+)\)", README.read_text())
    }
    unlinked = [p.name for p in DOCS.glob("*.md") if p.resolve() not in linked]
    assert not unlinked, f"README.md does not point to: {unlinked}"


def test_design_notes_hold_what_the_code_cites() -> None:
    text = (DOCS / "design.md").read_text()
    for heading in ("The pipeline", "Camera convention", "One image from acquisition to the catalogue"):
        assert re.search(rf"^## {heading}", text, flags=re.MULTILINE), heading
    cameras = (ROOT / "miner_core" / "geometry" / "cameras.py").read_text()
    for rule in ("x_cam = R @ x_world + t", "-R.T @ t", "(W - 1) / 2", "K @ x_cam / z"):
        assert rule in cameras and rule in text, rule


def test_no_new_citation_of_the_missing_design_file() -> None:
    """Docstrings cite docs/design.md; ``DESIGN.md`` (not in the repository) only where an edit is pending."""
    citing = {
        str(p.relative_to(ROOT))
        for folder in ("miner_core", "flows", "tests")
        for p in (ROOT / folder).rglob("*.py")
        if "DESIGN.md" in p.read_text() and p.name != "test_docs.py"
    }
    assert citing <= DESIGN_CITATIONS_PENDING, sorted(citing - DESIGN_CITATIONS_PENDING)
