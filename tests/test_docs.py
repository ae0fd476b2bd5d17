"""Every example of the user docs runs as written: the ```sh and ```python blocks of README.md and
docs/index.md, pipeline.md, io.md and synth.md, in order, each document in a fresh folder.

A ```sh line `facefit ARGS` runs as facefit.cli.main(ARGS) and must exit 0; a ```python block is
executed. ```bash blocks (tools/setup.sh, run_demo.sh, run_tests.sh: the installation, which is how
this suite itself is run) and ```text blocks (synopses, layouts) are not run. To keep this quick,
a document's folder starts with `db/` holding the session's small database, already registered, so
`make-db --out db` and `register db` find those scans complete.
"""
from __future__ import annotations

import re
import shlex
import shutil
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ["README.md", "docs/index.md", "docs/pipeline.md", "docs/io.md", "docs/synth.md"]
BLOCK = re.compile(r"^```(\w*)\n(.*?)^```", re.M | re.S)


def runnable_blocks(text: str) -> list[tuple[str, str]]:
    """The (language, code) of the ```sh and ```python blocks, in order."""
    return [(lang, code) for lang, code in BLOCK.findall(text) if lang in ("sh", "python")]


def test_every_doc_has_runnable_examples_and_no_machine_paths():
    for doc in DOCS:
        text = (ROOT / doc).read_text()
        assert runnable_blocks(text), f"{doc} has no ```sh or ```python example"
        for _lang, code in BLOCK.findall(text):
            assert "/work/" not in code and "/home/" not in code and "/root/" not in code, f"{doc}: a machine path"


@pytest.mark.parametrize("doc", DOCS)
def test_doc_examples_run(doc, registered_db, tmp_path, monkeypatch, capsys):
    from facefit.cli import main

    shutil.copytree(registered_db, tmp_path / "db")
    monkeypatch.chdir(tmp_path)
    n_commands = 0
    for lang, code in runnable_blocks((ROOT / doc).read_text()):
        if lang == "python":
            exec(compile(code, f"{doc} example", "exec"), {"__name__": "__doc_example__"})
            n_commands += 1
            continue
        for line in code.splitlines():
            line = line.split(" #")[0].strip()
            if not line or line.startswith("#"):
                continue
            words = shlex.split(line)
            assert words[0] == "facefit", f"{doc}: a ```sh line that is not a facefit command: {line}"
            rc = main(words[1:])
            assert rc == 0, f"{doc}: `{line}` exited {rc}:\n{capsys.readouterr().err[-2000:]}"
            n_commands += 1
    assert n_commands > 0
