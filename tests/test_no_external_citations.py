"""The repository cites only what it contains: docs/method.md for the method and the paper by its
sections, never notes or folders that live outside the repository.

The forbidden names are built by concatenation so that this file does not match itself.
"""

from __future__ import annotations

from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCANNED = ("src", "tests", "docs", "benchmarks", "README.md")
FORBIDDEN = tuple(s.encode() for s in (
    "METHOD" + ".md",
    "ARCHITECTURE" + ".md",
    "NOTES" + ".md",
    "STYLE" + ".md",
    "shared" + "/seed",
    ".." + "/shared",
    "/" + "work/",  # the development machine's folders (benchmark JSON too: run folders as OUT/...)
))
SKIP_DIRS = {"__pycache__", ".pytest_cache", ".mypy_cache", ".ruff_cache"}


def _files():
    for name in SCANNED:
        top = ROOT / name
        if top.is_file():
            yield top
            continue
        if not top.is_dir():
            continue
        for path in sorted(top.rglob("*")):
            rel = path.relative_to(ROOT).parts
            if any(p in SKIP_DIRS or p.endswith(".egg-info") for p in rel):
                continue  # caches and the generated package metadata
            if path.is_file() and not path.is_symlink():
                yield path


def _is_binary(data: bytes) -> bool:
    return b"\0" in data[:8192]


def test_no_citation_of_files_outside_the_repository():
    hits = []
    for path in _files():
        data = path.read_bytes()
        if _is_binary(data):
            continue
        for lineno, line in enumerate(data.splitlines(), 1):
            for bad in FORBIDDEN:
                if bad in line:
                    hits.append(f"{path.relative_to(ROOT)}:{lineno}: {bad.decode()}")
    assert not hits, ("files cite notes outside the repository (cite docs/method.md or the paper's "
                      "section instead):\n" + "\n".join(hits))


def test_the_scan_sees_the_method_page():
    files = {p.relative_to(ROOT).as_posix() for p in _files()}
    assert "docs/method.md" in files
    assert "README.md" in files
    assert any(f.startswith("src/cari4d/") for f in files)
