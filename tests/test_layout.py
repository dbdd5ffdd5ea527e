"""The code's layout: no import cycle among the modules of hermpdqn and benchmarks, counting a
function's own (lazy) imports too: a lazy import hides a cycle from Python, not from a reader."""

from __future__ import annotations

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _is_type_checking(node: ast.If) -> bool:
    return isinstance(node.test, ast.Name) and node.test.id == "TYPE_CHECKING"


def import_graph() -> dict[str, set[str]]:
    """Module -> project modules it imports when it loads."""
    files = {
        _module_name(p): p
        for pkg in ("hermpdqn", "benchmarks")
        for p in (ROOT / pkg).rglob("*.py")
        if "runs" not in p.relative_to(ROOT).parts  # benchmarks' scratch (a venv among them)
    }
    graph: dict[str, set[str]] = {}
    for name, path in files.items():
        edges: set[str] = set()
        tree = ast.parse(path.read_text())
        typing_only = {
            id(inner)
            for node in ast.walk(tree)
            if isinstance(node, ast.If) and _is_type_checking(node)
            for inner in ast.walk(node)
        }
        for node in ast.walk(tree):  # every import, a function's own (lazy) ones included
            if id(node) in typing_only:
                continue
            if isinstance(node, ast.Import):
                edges |= {a.name for a in node.names if a.name in files}
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                for a in node.names:
                    full = f"{node.module}.{a.name}"
                    if full in files:
                        edges.add(full)
                    elif node.module in files:
                        edges.add(node.module)
        graph[name] = edges - {name}
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return [*stack[stack.index(nxt) :], nxt]
            if nxt not in state and (found := visit(nxt)):
                return found
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (found := visit(node)):
            return found
    return None


def test_find_cycle_finds_a_planted_cycle() -> None:
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None


def test_no_import_cycle() -> None:
    graph = import_graph()
    assert "benchmarks._results" in graph["benchmarks.aggregate"] & graph["benchmarks.reproduce"]
    assert find_cycle(graph) is None, " -> ".join(find_cycle(graph) or [])


def test_benchmarks_stay_a_small_set_of_scripts() -> None:
    """benchmarks/ holds scripts that write RESULTS.md, not a second library: at most 2,000 lines
    of Python in all, none over 500 (the machinery the test suite shares lives in tests/)."""
    sizes = {p.name: len(p.read_text().splitlines()) for p in (ROOT / "benchmarks").glob("*.py")}
    assert sum(sizes.values()) <= 2000, sizes
    assert max(sizes.values()) <= 500, sizes


def _github_anchor(heading: str) -> str:
    """The anchor GitHub gives a Markdown heading: lower case, punctuation but ``-`` and ``_``
    dropped, spaces as ``-``."""
    text = re.sub(r"[^\w\- ]", "", heading.strip().lower())
    return text.replace(" ", "-")


def test_links_into_markdown_files_name_existing_headings() -> None:
    """Every ``file.md#anchor`` link of the README and docs/ lands on a heading of that file
    (GitHub numbers repeated headings ``-1``, ``-2``, ...), so a retitled RESULTS.md section
    cannot leave a dead link on the front page."""
    anchors: dict[Path, set[str]] = {}

    def anchors_of(path: Path) -> set[str]:
        if path not in anchors:
            seen: dict[str, int] = {}
            for line in path.read_text().splitlines():
                if m := re.match(r"#{1,6} (.*)", line):
                    base = _github_anchor(m.group(1))
                    seen[base] = seen.get(base, -1) + 1
                    anchors.setdefault(path, set()).add(
                        f"{base}-{seen[base]}" if seen[base] else base
                    )
        return anchors.get(path, set())

    dead = []
    for doc in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]:
        for target, anchor in re.findall(r"\]\(([^)#\s]*\.md)#([^)\s]+)\)", doc.read_text()):
            path = (doc.parent / target).resolve()
            if path.exists() and anchor not in anchors_of(path):
                dead.append(f"{doc.relative_to(ROOT)} -> {target}#{anchor}")
    assert not dead, dead
