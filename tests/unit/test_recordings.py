"""Interchange format of SPEC section 9: read, validate with the line named, write."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from nmes.recordings import Recording, RecordingError, parse_csv, read_csv, to_csv, write_csv

HEADER = "t_s,ref_deg,angle_deg,pw_us"


def test_reads_every_shared_recording(recordings_dir: Path) -> None:
    for path in sorted(recordings_dir.glob("*.csv")):
        rec = read_csv(path)
        assert len(rec) >= 2500
        assert rec.ts_s == pytest.approx(0.01)
        assert np.all(np.diff(rec.t_s) > 0)


def test_round_trip_keeps_extra_columns(tmp_path: Path) -> None:
    rec = Recording(t_s=[0.0, 0.005, 0.01], ref_deg=[10, 10.5, 11], angle_deg=[0, 0.1, 0.3],
                    pw_us=[150, 151, 153], extra={"u_us": [0.0, 1.0, 3.0]}, name="x")
    path = tmp_path / "x.csv"
    write_csv(rec, path)
    back = read_csv(path)
    assert back.columns() == [*HEADER.split(","), "u_us"]
    for col in rec.columns():
        np.testing.assert_array_equal(back.column(col), rec.column(col))
    assert to_csv(back) == to_csv(rec)


@pytest.mark.parametrize(("text", "message"), [
    ("", "line 1: the file is empty"),
    ("t_s,ref_deg,pw_us\n0,1,2\n", "line 1: missing column(s) angle_deg"),
    (f"{HEADER}\n", "line 2: the file has a header but no samples"),
    (f"{HEADER}\n0,1,2,3\n0.01,1,x,3\n", "line 3: column angle_deg: 'x' is not a number"),
    (f"{HEADER}\n0,1,2,inf\n", "line 2: column pw_us: 'inf' is not finite"),
    (f"{HEADER}\n0,1,2,3\n0.02,1,2,3\n0.01,1,2,3\n", "line 4: t_s=0.01 does not increase"),
    (f"{HEADER}\n0,1,2,3\n0.01,1,2\n", "line 3: 3 fields, the header has 4"),
    ("t_s,t_s,ref_deg,angle_deg,pw_us\n", "line 1: a column name appears twice"),
])
def test_invalid_files_name_the_line(text: str, message: str) -> None:
    with pytest.raises(RecordingError) as info:
        parse_csv(text)
    assert message in str(info.value)


def test_read_csv_prefixes_the_file_name(tmp_path: Path) -> None:
    path = tmp_path / "run7.csv"
    path.write_text(f"{HEADER}\n0,1,2,3\n0,1,2,3\n")
    with pytest.raises(RecordingError, match=r"run7.csv: line 3"):
        read_csv(path)


def test_columns_of_unequal_length_are_rejected() -> None:
    with pytest.raises(RecordingError, match="ref_deg"):
        Recording(t_s=[0, 1], ref_deg=[0], angle_deg=[0, 1], pw_us=[0, 1])
