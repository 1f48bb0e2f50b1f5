"""``jaxfusion terrain`` on a damaged Humminbird recording built here (records out of order, a
hole in the record numbers): the map is made and the summary counts the damage."""

import importlib.util
import pathlib

from jaxfusion import cli


def _hb():
    path = pathlib.Path(__file__).resolve().parents[1] / "unit" / "io" / "test_humminbird.py"
    spec = importlib.util.spec_from_file_location("_humminbird_helpers", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_terrain_of_a_damaged_humminbird_recording_counts_the_damage(tmp_path, capsys):
    rec = tmp_path / "Rec00001"
    rec.mkdir()
    recs = [(6 * k, 300 * k, 50 + (k % 7)) for k in range(60)]
    del recs[20]  # one record lost
    recs.insert(30, (30, 1500))  # an old record written again, out of place
    _hb()._son(rec, recs)
    rc = cli.main(["terrain", str(rec), "-o", str(tmp_path / "t.map.npz")])
    out = capsys.readouterr().out
    assert rc == 0
    assert "soundings: 59 read" in out
    assert "records: 1 records skipped; 1 records missing (holes in the record numbers)" in out
    assert "out of order: record 30 at 1500 ms after record 180 at 9000 ms (dropped)" in out
