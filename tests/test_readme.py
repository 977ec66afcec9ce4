"""The README as a newcomer uses it: every code block runs as written, every link leads somewhere.

The ``sh`` blocks' ``backchannel`` lines run for real, in order, in one temporary folder (the README
keeps them tiny); their ``make`` lines must name targets of the Makefile. The Python blocks then run
as written in that folder, each in its own interpreter. Every ``backchannel`` command the README
names, in a block or inline, uses only options its ``--help`` lists, and every relative link of the
README, CONTRIBUTING.md and docs/ resolves to a file (and, with ``#``, to one of its headings).
"""

from __future__ import annotations

import contextlib
import io
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from backchannel.cli import main

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
MAX_LINES = 150

FENCE = re.compile(r"^```(\w*)\n(.*?)^```", re.MULTILINE | re.DOTALL)
LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")
INLINE = re.compile(r"`(backchannel [^`]+)`")


def blocks(text: str, language: str) -> list[str]:
    """The fenced code blocks of ``text`` in ``language``, in order."""
    return [body for lang, body in FENCE.findall(text) if lang == language]


def command_lines(block: str, program: str) -> list[str]:
    """The lines of a shell block that run ``program``, their trailing comments dropped."""
    out = []
    for line in block.splitlines():
        words = shlex.split(line, comments=True)
        if words and words[0] == program:
            out.append(shlex.join(words))
    return out


def readme_commands(text: str) -> list[list[str]]:
    """Every ``backchannel`` command of the README, from its sh blocks and its inline code, as words."""
    lines = [line for block in blocks(text, "sh") for line in command_lines(block, "backchannel")]
    lines += INLINE.findall(FENCE.sub("", text))
    return [shlex.split(line)[1:] for line in lines]


def help_text(words: list[str]) -> str | None:
    """The ``--help`` of the command ``words`` names (None when they name none)."""
    out = io.StringIO()
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(io.StringIO()):
            code = main([*words, "--help"])
    except SystemExit as exc:
        code = exc.code
    text = out.getvalue()
    return text if not code and f"Usage: backchannel {' '.join(words)} " in text else None


def command_help(words: list[str]) -> tuple[list[str], str]:
    """The longest leading run of ``words`` that names a command, and its ``--help``."""
    leading = words[: next((i for i, w in enumerate(words) if w.startswith("-")), len(words))]
    for k in range(len(leading), 0, -1):
        text = help_text(leading[:k])
        if text is not None:
            return leading[:k], text
    raise AssertionError(f"README: `backchannel {' '.join(words)}` names no command")


def test_the_readme_fits_a_screen_or_three() -> None:
    lines = README.read_text().splitlines()
    assert len(lines) <= MAX_LINES, f"README.md has {len(lines)} lines, at most {MAX_LINES}"


def test_every_option_the_readme_prints_exists() -> None:
    commands = readme_commands(README.read_text())
    assert len(commands) >= 5  # the pipeline's five at least
    for words in commands:
        name, text = command_help(words)
        listed = set(re.findall(r"(?<![\w-])--[a-z][\w-]*", text))
        for option in (w.split("=")[0] for w in words if w.startswith("--")):
            assert option in listed, f"README: `backchannel {' '.join(name)}` has no option {option}"


def test_make_lines_name_makefile_targets() -> None:
    targets = set(re.findall(r"^([\w.-]+):(?!=)", (ROOT / "Makefile").read_text(), re.MULTILINE))
    lines = [line for block in blocks(README.read_text(), "sh") for line in command_lines(block, "make")]
    assert lines, "the README shows no make command"
    for line in lines:
        for target in shlex.split(line)[1:]:
            assert target in targets, f"README: `{line}`: the Makefile has no target {target!r}"


def slug(heading: str) -> str:
    """A heading's anchor as GitHub makes it: lower case, punctuation dropped, spaces as hyphens."""
    text = re.sub(r"[^\w\- ]", "", heading.strip().lower())
    return text.replace(" ", "-")


def anchors(path: Path) -> set[str]:
    text = FENCE.sub("", path.read_text())
    return {slug(m) for m in re.findall(r"^#{1,6} (.+)$", text, re.MULTILINE)}


def pages() -> list[Path]:
    return [README, ROOT / "CONTRIBUTING.md", *sorted((ROOT / "docs").glob("*.md"))]


@pytest.mark.parametrize("page", pages(), ids=lambda p: str(p.relative_to(ROOT)))
def test_relative_links_resolve(page: Path) -> None:
    for target in LINK.findall(FENCE.sub("", page.read_text())):
        if re.match(r"[a-z][a-z+.-]*:", target):  # http:, https:, mailto:
            continue
        file, _, anchor = target.partition("#")
        resolved = (page.parent / file).resolve() if file else page
        where = f"{page.relative_to(ROOT)}: link {target!r}"
        assert resolved.is_file(), f"{where}: no file {resolved}"
        assert ROOT in resolved.parents, f"{where}: outside the repository"
        if anchor and resolved.suffix == ".md":
            assert anchor in anchors(resolved), f"{where}: {resolved.name} has no heading #{anchor}"


@pytest.mark.parametrize("page", pages(), ids=lambda p: str(p.relative_to(ROOT)))
def test_the_design_is_pointed_to_inside_the_repository(page: Path) -> None:
    assert "DESIGN.md" not in page.read_text(), f"{page.relative_to(ROOT)}: the design is docs/design.md"


def test_the_readme_runs_as_written(tmp_path: Path) -> None:
    """The five commands on a tiny corpus, then the Python example on what they wrote."""
    text = README.read_text()
    shims = tmp_path / "bin"
    shims.mkdir()
    shim = shims / "backchannel"  # the command as installed, on this interpreter and this package
    shim.write_text(f'#!/bin/sh\nexec {shlex.quote(sys.executable)} -m backchannel "$@"\n')
    shim.chmod(0o755)
    env = {**os.environ, "PATH": f"{shims}{os.pathsep}{os.environ['PATH']}"}
    work = tmp_path / "work"
    work.mkdir()

    lines = [line for block in blocks(text, "sh") for line in command_lines(block, "backchannel")]
    assert len(lines) >= 5
    for line in lines:
        done = subprocess.run(line, shell=True, cwd=work, env=env, capture_output=True, text=True)
        assert done.returncode == 0, f"README: `{line}` exited {done.returncode}:\n{done.stderr[-3000:]}"

    written = re.findall(r"^\| `[a-z ]+` \| `([^`]+)`", text, re.MULTILINE)  # the table of outputs
    assert len(written) >= 5
    for name in written:
        assert (work / name).exists(), f"README: the pipeline should have written {name}"

    examples = blocks(text, "python")
    assert examples, "the README has no Python example"
    for code in examples:
        done = subprocess.run([sys.executable, "-c", code], cwd=work, env=env, capture_output=True, text=True)
        assert done.returncode == 0, f"README's Python example failed:\n{done.stderr[-3000:]}"
        assert done.stdout.strip(), "README's Python example printed nothing"
