"""The truth log's size limit: the writer stops at it with one warning, the reader reads what
was written (qball_common.truthlog)."""
from __future__ import annotations

import logging
import struct

import numpy as np
import pytest

from sitl import layout as ly
from qball_common.truthlog import (FLAG_SIZE_LIMIT, HEADER_BYTES, ROW, ROW_BYTES, TruthLogWriter,
                           read_truth_log)


def rows(n: int, seed: int = 0):
    """n distinct (X, aux, u) rows; X's step counter is 4 k (one row per 4 ms HIL step)."""
    rng = np.random.default_rng(seed)
    for k in range(1, n + 1):
        X = rng.standard_normal(ly.N_STATE)
        X[ly.X_STEP] = 4 * k
        yield X, rng.standard_normal(ly.N_AUX), rng.uniform(0.0, 1.0, 4)


def test_writer_stops_at_the_size_limit_with_one_warning_and_the_reader_reads_the_rows(
        tmp_path, caplog):
    """Given a writer limited to the header plus 10.5 rows,
    when 40 rows are written,
    then the first 10 are in the file (whose size is 16 + 10 x 336 bytes, within the limit),
    the 11th and later writes return False and write nothing, one warning names the file and
    the limit, the header's flags say the log stopped at its limit, and the reader returns
    exactly the 10 rows written (and says the log stopped)."""
    path = tmp_path / "truth.bin"
    limit = HEADER_BYTES + int(10.5 * ROW_BYTES)
    w = TruthLogWriter(path, max_bytes=limit)
    written = []
    with caplog.at_level(logging.WARNING, logger="qball_common.truthlog"):
        for k, (X, aux, u) in enumerate(rows(40)):
            ok = w.write(X, aux, u)
            assert ok == (k < 10)
            if ok:
                written.append((X, aux, u))
        w.close()
    stops = [r for r in caplog.records if "size limit" in r.getMessage()]
    assert len(stops) == 1
    assert str(path) in stops[0].getMessage() and "0.003544 MB" in stops[0].getMessage()
    assert w.stopped and w.rows == 10
    data = path.read_bytes()
    assert len(data) == HEADER_BYTES + 10 * ROW_BYTES <= limit
    assert struct.unpack("<II", data[8:16]) == (ROW, FLAG_SIZE_LIMIT)

    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="qball_common.truthlog"):
        lg = read_truth_log(path, dt_s=1e-3)
    assert "stopped at its size limit after 10 rows (t = 0.040 s)" in caplog.text
    assert lg.state.shape == (10, ly.N_STATE)
    for i, (X, aux, u) in enumerate(written):
        np.testing.assert_array_equal(lg.state[i], X)
        np.testing.assert_array_equal(lg.aux[i], aux)
        np.testing.assert_array_equal(lg.u[i], u)
    np.testing.assert_allclose(lg.t_s, 0.004 * np.arange(1, 11), rtol=0, atol=1e-15)


def test_without_a_limit_every_row_is_written_and_read_silently(tmp_path, caplog):
    path = tmp_path / "truth.bin"
    w = TruthLogWriter(path)
    with caplog.at_level(logging.WARNING, logger="qball_common.truthlog"):
        for X, aux, u in rows(300):
            assert w.write(X, aux, u)
        w.close()
        lg = read_truth_log(path)
    assert caplog.records == []
    assert len(lg.t_s) == 300 and not w.stopped
    assert struct.unpack("<II", path.read_bytes()[8:16]) == (ROW, 0)


def test_a_limit_below_one_row_keeps_a_readable_empty_log(tmp_path):
    path = tmp_path / "truth.bin"
    w = TruthLogWriter(path, max_bytes=100)
    assert not w.write(*next(rows(1)))
    w.close()
    assert read_truth_log(path).state.shape == (0, ly.N_STATE)
    with pytest.raises(ValueError, match="must be > 0 bytes"):
        TruthLogWriter(tmp_path / "other.bin", max_bytes=0)


def test_a_report_reads_a_log_that_stopped_at_its_limit(tmp_path, monkeypatch):
    """Given the synthetic flight of test_report (truth every 4 ms to sim t = 40 s, the true
    vehicle a known offset from the reference) written by a writer limited to 5000 rows (sim
    t <= 20 s),
    when the flight report is built,
    then the truth errors are those of the rows written: 3126 samples in flight time 5-35 s
    (sim 7.5-20.0 s), each the known offset."""
    import functools

    import test_report as tr
    from gcs_tools.report import build_report, load_flight

    monkeypatch.setattr(tr, "TruthLogWriter", functools.partial(
        TruthLogWriter, max_bytes=HEADER_BYTES + 5000 * ROW_BYTES))
    tr.write_tlog(tmp_path / "flight.tlog")
    tr.write_truth(tmp_path / "truth.bin")
    rep = build_report(load_flight(tmp_path / "flight.tlog", tmp_path / "truth.bin"),
                       [(5.0, 35.0)])
    truth = rep["sources"]["truth"]
    assert truth["n_samples_5_35"] == 3126
    for i, ax in enumerate("xyz"):
        assert truth[f"mean_abs_err_{ax}_5_35_m"] == pytest.approx(abs(tr.TRUTH_OFFSET_M[i]),
                                                                   abs=2e-6)
