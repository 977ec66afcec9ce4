"""The IEMOCAP reader against a byte-faithful miniature with every quirk of iemocap.md section 11."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from backchannel import DataError
from backchannel.corpus import IemocapConfig, read_corpus, read_iemocap

from iemocap_fixture import DialogTruth


@pytest.fixture(scope="module")
def corpus(iemocap):
    root, _ = iemocap
    return read_corpus(root)


def test_dialogs_sessions_and_speakers(corpus, iemocap) -> None:
    _, truth = iemocap
    assert corpus.format == "iemocap"
    assert [d.id for d in corpus] == sorted(truth)  # the ._ junk and the broken dialog are not dialogs
    assert corpus.sessions == ["Session1", "Session3", "Session5"]
    d = corpus.dialog("Ses01F_impro01")
    assert [s.id for s in d.speakers] == ["Ses01_F", "Ses01_M"]
    assert d.metadata["marker_wearer"] == "Ses01_F"
    assert corpus.dialog("Ses03M_impro05a").metadata["marker_wearer"] == "Ses03_M"


def test_broken_dialog_is_reported_and_skipped(corpus) -> None:
    [problem] = [p for p in corpus.problems if p.where == "Ses05F_impro01"]
    assert problem.severity == "error" and "Ses05F_impro01.wav: unreadable audio" in problem.message


def _utterances(truth: DialogTruth, letter: str) -> list[tuple[str, float, float, str]]:
    rows = [(u.utt, u.start, u.end, u.text) for u in truth.utts if u.utt and u.speaker == letter]
    return sorted(rows, key=lambda r: (r[1], r[2], r[0]))


@pytest.mark.parametrize("dialog_id", ["Ses01F_impro01", "Ses03M_impro05a", "Ses05M_script01_1b"])
def test_utterances_read_back_exactly(corpus, iemocap, dialog_id: str) -> None:
    _, truth = iemocap
    d = corpus.dialog(dialog_id)
    for speaker, letter in zip(d.speakers, "FM", strict=True):
        got = [(e.label, e.start, e.end, e.text) for e in speaker.of("utterance")]
        expected = _utterances(truth[dialog_id], letter)
        assert [g[0] for g in got] == [e[0] for e in expected]  # sorted by start, XX lines kept
        for g, e in zip(got, expected, strict=True):
            assert g[1] == pytest.approx(e[1], abs=1e-9) and g[2] == pytest.approx(e[2], abs=1e-9)
            assert g[3] == e[3]
        assert all(
            e.source.endswith(f"transcriptions/{dialog_id}.txt:{e.source.rsplit(':', 1)[1]}")
            for e in speaker.of("utterance")
        )


def test_out_of_order_and_overlapping_turns(corpus) -> None:
    d = corpus.dialog("Ses01F_impro01")
    m = d.speaker("Ses01_M").of("utterance")
    assert [e.label for e in m] == [f"Ses01F_impro01_M00{i}" for i in range(4)]  # M002 (13.2 s) sorted before M003
    f000 = d.speaker("Ses01_F").of("utterance")[0]
    assert m[0].start < f000.end  # overlap kept


def test_end_before_start_is_swapped_and_reported(corpus) -> None:
    d = corpus.dialog("Ses05M_script01_1b")
    xx = [e for e in d.speaker("Ses05_F").of("utterance") if e.label == "Ses05M_script01_1b_FXX2"][0]
    assert (xx.start, xx.end) == (pytest.approx(7.4741), pytest.approx(7.9121))
    assert any("before it starts" in p.message and p.where.endswith("Ses05M_script01_1b.txt:4") for p in d.problems)
    empty = [e for e in d.speaker("Ses05_M").of("utterance") if e.label == "Ses05M_script01_1b_MXX0"][0]
    assert empty.text == ""  # the XX line whose text is empty


def test_untimed_lines_are_kept_counted_and_reported(corpus) -> None:
    d = corpus.dialog("Ses01F_impro01")
    assert [u.text for u in d.speaker("Ses01_M").untimed] == ["Yeah."]
    assert [u.text for u in d.speaker("Ses01_F").untimed] == ["[LAUGHTER]"]
    assert d.speaker("Ses01_M").untimed[0].source.endswith("Ses01F_impro01.txt:4")
    assert d.metadata["untimed_lines"] == 2
    assert any("2 untimed line(s)" in p.message for p in d.problems)


def test_laughs_from_forced_alignment_and_laughter_only_utterances(corpus, iemocap) -> None:
    _, truth = iemocap
    for dialog_id, t in truth.items():
        d = corpus.dialog(dialog_id)
        for speaker, letter in zip(d.speakers, "FM", strict=True):
            got = [(e.start, e.end) for e in speaker.of("laugh")]
            expected = sorted((a, b) for a, b, _ in t.laughs[letter])
            assert got == [(pytest.approx(a, abs=1e-9), pytest.approx(b, abs=1e-9)) for a, b in expected]
    f = corpus.dialog("Ses01F_impro01").speaker("Ses01_F").of("laugh")
    assert f[0].source.endswith("Ses01F_impro01.txt:6")  # no .wdseg: the laughter-only utterance's span
    assert "/ForcedAlignment/Ses01F_impro01/Ses01F_impro01_F003.wdseg:" in f[1].source  # ++LAUGHTER++ row
    m = corpus.dialog("Ses01F_impro01").speaker("Ses01_M").of("laugh")[0]
    assert m.source.endswith("Ses01F_impro01_M001.wdseg:" + m.source.rsplit(":", 1)[1])  # glued husband.[LAUGHTER]
    d2 = corpus.dialog("Ses03M_impro05a")
    assert not d2.speaker("Ses03_M").of("laugh")  # an XX line with laughter and speech cannot be placed
    assert d2.metadata["laughs_without_alignment"] == 1


def test_wdseg_offset_option(iemocap) -> None:
    root, _ = iemocap
    shifted = read_iemocap(root, config=IemocapConfig(wdseg_offset_frames=2))
    laugh = shifted.dialog("Ses01F_impro01").speaker("Ses01_M").of("laugh")[0]
    assert laugh.start == pytest.approx(7.2 + 2.43)


def test_verbal_backchannels(corpus, iemocap) -> None:
    _, truth = iemocap
    for dialog_id, t in truth.items():
        d = corpus.dialog(dialog_id)
        for speaker, letter in zip(d.speakers, "FM", strict=True):
            assert sorted(e.label for e in speaker.of("backchannel")) == sorted(t.backchannels[letter])


def test_emotions_are_metadata(corpus, iemocap) -> None:
    _, truth = iemocap
    for dialog_id, t in truth.items():
        emotions = corpus.dialog(dialog_id).metadata["emotions"]
        assert {k: v["emotion"] for k, v in emotions.items()} == t.emotions
        assert not any("XX" in k for k in emotions)  # XX lines have no evaluation


def test_channel_map_decided_from_the_data(corpus, iemocap) -> None:
    _, truth = iemocap
    for dialog_id, t in truth.items():
        d = corpus.dialog(dialog_id)
        for speaker, letter in zip(d.speakers, "FM", strict=True):
            assert speaker.audio.channel == t.channels[letter], dialog_id
        decision = d.metadata["channel_decision"]
        assert decision["how"] == "data" and decision["score"] > 3
        assert decision["probed_s"] < d.duration  # read only solo speech, not whole channels


def test_channel_override(iemocap) -> None:
    root, _ = iemocap
    c = read_iemocap(root, channel_overrides={"Ses01F_impro01": {"F": 1, "M": 0}})
    d = c.dialog("Ses01F_impro01")
    assert d.speaker("Ses01_F").audio.channel == 1 and d.metadata["channel_decision"]["how"] == "override"


def _matches(detected, truth_spans, tol=0.3) -> bool:
    if len(detected) != len(truth_spans):
        return False
    return all(
        abs(e.start - a) <= tol and abs(e.end - b) <= tol for e, (a, b) in zip(detected, truth_spans, strict=True)
    )


def test_nods_and_shakes_of_the_marker_wearer_only(corpus, iemocap) -> None:
    _, truth = iemocap
    for dialog_id, t in truth.items():
        d = corpus.dialog(dialog_id)
        wearer = d.speaker(f"Ses0{t.session}_{t.wearer}")
        partner = d.partner(wearer.id)
        assert _matches(wearer.of("nod"), t.nods), (dialog_id, wearer.of("nod"))
        assert _matches(wearer.of("head_shake"), t.shakes), (dialog_id, wearer.of("head_shake"))
        assert not partner.of("nod") and not partner.of("head_shake")
        assert "partner wore no markers" in d.metadata["head_data"]


def test_malformed_line_is_reported_with_file_and_line(iemocap, tmp_path: Path) -> None:
    root, _ = iemocap
    copy = tmp_path / "copy"
    shutil.copytree(root, copy)
    path = copy / "IEMOCAP_full_release/Session3/dialog/transcriptions/Ses03M_impro05a.txt"
    lines = path.read_text().splitlines()
    lines.insert(2, "this line is garbage")
    path.write_text("\r\n".join(lines) + "\r\n")  # CRLF tolerated too
    c = read_iemocap(copy)
    d = c.dialog("Ses03M_impro05a")
    bad = [p for p in d.problems if p.where.endswith("Ses03M_impro05a.txt:3")]
    assert bad and "'this line is garbage'" in bad[0].message and bad[0].severity == "error"
    assert len(d.speaker("Ses03_M").of("utterance")) == 3  # the rest is read


def test_strict_turns_problems_into_an_error(iemocap) -> None:
    root, _ = iemocap
    with pytest.raises(DataError, match="Ses05F_impro01"):
        read_corpus(root, strict=True)


def test_not_an_iemocap_folder(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="expected a corpus.toml .* or IEMOCAP's Session"):
        read_corpus(tmp_path)
