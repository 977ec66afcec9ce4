"""The folder format: writer -> reader round trips, ELAN/TextGrid tiers, and every kind of bad input."""

from __future__ import annotations

import shutil
import tomllib
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf
import tomli_w
from praatio import textgrid
from praatio.utilities.constants import Interval, Point
from pympi import Elan

from backchannel import DataError
from backchannel.corpus import (
    AudioSource,
    DialogRecord,
    Event,
    EventRecord,
    FolderCorpusWriter,
    Speaker,
    read_corpus,
)

SR = 16000


def _record(dialog_id: str, session: str, *, stereo: bool, rng: np.random.Generator) -> DialogRecord:
    audio = {s: (0.1 * rng.standard_normal(SR * 6)).astype(np.float32) for s in ("A", "B")}
    events = [
        EventRecord("A", "utterance", 0.5, 2.25, "so, what happened next?"),
        EventRecord("B", "utterance", 2.0, 4.0, 'he said "no"'),
        EventRecord("B", "laugh", 3.1, 3.9),
        EventRecord("A", "nod", 4.2, 4.6),
        EventRecord("A", "gaze", 1.0, 5.0),
        EventRecord("B", "gaze", 1.5, 2.5),
        EventRecord("A", "smile", 5.0, 5.0),  # a point event
    ]
    return DialogRecord(dialog_id, session, ("A", "B"), audio, SR, events, stereo=stereo, metadata={"topic": "x"})


@pytest.fixture()
def written(tmp_path: Path, rng: np.random.Generator) -> tuple[Path, list[DialogRecord]]:
    root = tmp_path / "corpus"
    writer = FolderCorpusWriter(
        root, name="toy", tiers={"{speaker} gaze": "gaze", "shared smiles": {"speaker": "B", "kind": "smile"}}
    )
    records = [_record("d1", "s1", stereo=False, rng=rng), _record("d2", "s2", stereo=True, rng=rng)]
    for r in records:
        writer.write(r)
    return root, records


def test_round_trip(written) -> None:
    root, records = written
    corpus = read_corpus(root)
    assert corpus.format == "folder" and corpus.name == "toy" and not corpus.all_problems()
    assert [d.id for d in corpus] == ["d1", "d2"] and corpus.sessions == ["s1", "s2"]
    for record, dialog in zip(records, corpus, strict=True):
        assert dialog.metadata == {"topic": "x"}
        for s in dialog.speakers:
            expected = sorted((e.kind, e.start, e.end, e.text or None) for e in record.events if e.speaker == s.id)
            got = sorted((e.kind, e.start, e.end, e.text) for e in s.events)
            assert got == expected
            audio = s.audio.read()
            np.testing.assert_allclose(audio, record.audio[s.id], atol=1.0 / 2**15)
    d2 = corpus.dialog("d2")
    assert d2.speaker("A").audio.path == d2.speaker("B").audio.path and d2.speaker("B").audio.channel == 1


def test_audio_is_read_lazily_and_by_segment(written) -> None:
    root, records = written
    s = read_corpus(root).dialog("d1").speaker("B")
    segment = s.audio.read(start=1.0, stop=1.5)
    assert segment.shape == (8000,)
    np.testing.assert_allclose(segment, records[0].audio["B"][16000:24000], atol=1.0 / 2**15)


def test_elan_and_textgrid_tiers(written) -> None:
    root, _ = written
    folder = root / "d1"
    eaf = Elan.Eaf()
    eaf.add_tier("A gaze")
    eaf.add_annotation("A gaze", 500, 1500, "partner")
    eaf.add_tier("notes")  # maps to nothing: reported
    eaf.add_annotation("notes", 100, 200, "ignore me")
    eaf.to_file(str(folder / "gaze.eaf"))
    grid = textgrid.Textgrid()
    grid.addTier(textgrid.IntervalTier("shared smiles", [Interval(2.0, 2.5, "smile")], 0, 6))
    grid.addTier(textgrid.PointTier("B gaze", [Point(3.0, "look")], 0, 6))
    grid.save(str(folder / "face.TextGrid"), format="long_textgrid", includeBlankSpaces=True)
    config = tomllib.loads((root / "corpus.toml").read_text())
    config["dialogs"]["d1"]["annotations"] = ["gaze.eaf", "face.TextGrid"]
    (root / "corpus.toml").write_text(tomli_w.dumps(config))

    d = read_corpus(root).dialog("d1")
    a_gaze = [(e.start, e.end) for e in d.speaker("A").of("gaze")]
    assert (0.5, 1.5) in a_gaze and len(a_gaze) == 2
    assert [e.label for e in d.speaker("A").of("gaze") if e.source.startswith(str(folder / "gaze.eaf"))] == ["partner"]
    assert [(e.start, e.end) for e in d.speaker("B").of("smile")] == [(2.0, 2.5)]
    assert (3.0, 3.0) in [(e.start, e.end) for e in d.speaker("B").of("gaze")]
    assert any("tier 'notes' maps to no speaker" in p.message for p in d.problems)


def _edit(root: Path, fn) -> None:
    config = tomllib.loads((root / "corpus.toml").read_text())
    fn(config)
    (root / "corpus.toml").write_text(tomli_w.dumps(config))


def test_bad_event_lines_are_reported_and_skipped(written) -> None:
    root, _ = written
    path = root / "d1" / "events.csv"
    with path.open("a") as f:
        f.write("A,laugh,abc,2\n")  # not a number
        f.write("C,laugh,1,2\n")  # unknown speaker
        f.write("A,giggle,1,2\n")  # unknown kind
        f.write("A,laugh,3,2\n")  # end before start
        f.write("A,laugh,30,31\n")  # after the audio
        f.write("A,laugh,5.8,6.3\n")  # a little past the end: clipped, kept
        f.write("A,laugh,5.9,9.0\n")  # far past: clipped and reported
    d = read_corpus(root).dialog("d1")
    by_line = {p.where.rsplit(":", 1)[1]: p for p in d.problems}
    n = len(path.read_text().splitlines())
    assert "expected start and end in seconds" in by_line[str(n - 6)].message
    assert "unknown speaker 'C'" in by_line[str(n - 5)].message
    assert "unknown event kind 'giggle'" in by_line[str(n - 4)].message
    assert "is before start" in by_line[str(n - 3)].message
    assert "starts after the audio ends" in by_line[str(n - 2)].message
    assert "clipped" in by_line[str(n)].message
    laughs = d.speaker("A").of("laugh")
    assert [(e.start, e.end) for e in laughs] == [(5.8, 6.0), (5.9, 6.0)]
    assert len(d.speaker("A").events) == 4 + 2


@pytest.mark.parametrize(
    "change,message",
    [
        (lambda c: c["dialogs"]["d2"].update(channels={"A": 0, "B": 5}), "channel 5 of dialog.wav does not exist"),
        (lambda c: c["dialogs"]["d2"].update(audio="missing.wav"), "no such file"),
        (lambda c: c["dialogs"]["d2"].update(speakers=["A"]), "speakers must be a list of two"),
        (lambda c: c["dialogs"]["d2"].update(folder="nowhere"), "no dialog folder"),
    ],
)
def test_broken_dialog_is_skipped_and_the_rest_read(written, change, message: str) -> None:
    root, _ = written
    _edit(root, change)
    corpus = read_corpus(root)
    assert [d.id for d in corpus] == ["d1"]
    [problem] = corpus.problems
    assert problem.where == "d2" and message in problem.message and problem.severity == "error"


def test_unreadable_audio_and_strict(written) -> None:
    root, _ = written
    (root / "d1" / "A.wav").write_bytes(b"not audio at all")
    corpus = read_corpus(root)
    assert [d.id for d in corpus] == ["d2"] and "A.wav" in corpus.problems[0].message
    with pytest.raises(DataError, match="d1"):
        read_corpus(root, strict=True)


def test_corpus_file_errors(tmp_path: Path, written) -> None:
    root, _ = written
    (root / "corpus.toml").write_text("name = [unclosed\n")
    with pytest.raises(DataError, match="corpus.toml: expected TOML"):
        read_corpus(root)
    (root / "corpus.toml").write_text('name = "x"\nversion = 7\n')
    with pytest.raises(DataError, match="version = 7; this toolkit reads version 1"):
        read_corpus(root)


def test_writer_refuses_a_non_empty_folder_and_resumes(written, rng) -> None:
    root, records = written
    with pytest.raises(DataError, match="exists and is not empty"):
        FolderCorpusWriter(root, name="again")
    writer = FolderCorpusWriter(root, name="toy", resume=True)
    assert writer.written == {"d1", "d2"}
    writer.write(_record("d3", "s1", stereo=False, rng=rng))
    assert [d.id for d in read_corpus(root)] == ["d1", "d2", "d3"]
    FolderCorpusWriter(root, name="fresh", overwrite=True)
    assert len(read_corpus(root)) == 0


def test_an_interrupted_write_leaves_the_corpus_readable(written, rng, monkeypatch) -> None:
    root, _ = written
    writer = FolderCorpusWriter(root, name="toy", resume=True)

    def fail(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr("backchannel.corpus._folder.os.replace", fail)
    with pytest.raises(OSError, match="disk full"):
        writer.write(_record("d9", "s9", stereo=False, rng=rng))
    monkeypatch.undo()
    assert [d.id for d in read_corpus(root)] == ["d1", "d2"]
    assert not [p for p in root.iterdir() if p.name.startswith(".d9")]  # the temporary folder is gone


def test_records_validate() -> None:
    with pytest.raises(DataError, match="ends .* before it starts"):
        Event("laugh", 2.0, 1.0, "x.csv:3")
    with pytest.raises(DataError, match="unknown event kind"):
        Event("giggle", 1.0, 2.0, "x.csv:3")  # type: ignore[arg-type]
    with pytest.raises(DataError, match="sorted"):
        Speaker("A", AudioSource(Path("a.wav")), (Event("laugh", 2, 3, "x"), Event("laugh", 1, 2, "x")))


def test_copy_is_self_contained(written, tmp_path: Path) -> None:
    root, _ = written
    moved = tmp_path / "moved"
    shutil.copytree(root, moved)
    assert len(read_corpus(moved)) == 2


def test_sf_wav_is_pcm16(written) -> None:
    root, _ = written
    assert sf.info(str(root / "d2" / "dialog.wav")).subtype == "PCM_16"
