"""``jaxfusion calibrate underwater`` on the real Lake Powell Humminbird recording, as a user types it."""

import calib
from jaxfusion import cli


def test_lake_powell_recording_calibrates_with_absorption_reported_as_not_identified(shared_data, tmp_path, capsys):
    rec = shared_data / "humminbird-lake-powell"
    out_json = tmp_path / "P.json"
    rc = cli.main(["calibrate", "underwater", str(rec), "--out", str(out_json)])
    out, err = capsys.readouterr()
    assert rc == cli.EXIT_OK, err
    assert "== beam B000" in out and "== beam B001" in out
    doc = calib.load_params(out_json)  # the params format the rest of the project reads
    beams = doc["underwater"]["beams"]
    assert set(beams) == {"B000", "B001"}
    for name, freq in (("B000", 83e3), ("B001", 200e3)):
        b = beams[name]
        assert b["conditions"]["frequency_hz"] == freq and b["conditions"]["frequency_from"] == "the recording"
        assert b["conditions"]["salinity_ppt"] == 0.5  # the .DAT says fresh water
        table = {r["parameter"]: r for r in b["table"]}
        # 1.0-6.6 m of fresh water: Francois-Garrison's 0.002-0.011 dB/m is below what the span resolves
        assert not table["absorption_db_per_m"]["identified"]
        assert b["absorption_from"] == "francois_garrison"
        assert b["echoes"]["depth_span_m"][1] - b["echoes"]["depth_span_m"][0] < 6.0
        assert b["echoes"]["multiples"] > 100
        # a reflection coefficient, physical where the report calls it identified
        if table["reflection_c"]["identified"]:
            assert 0.0 < table["reflection_c"]["value"] <= 1.0 and b["reflection"]
    assert beams["B001"]["echoes"]["clipped"] > beams["B000"]["echoes"]["clipped"]  # the 200 kHz echo saturates
    assert doc["fits"]["underwater_B000"]["message"] == ["successful"]
    assert "uncalibrated counts taken as proportional to dB" in out


def test_simulated_underwater_calibration_stays_available(tmp_path, capsys):
    rc = cli.main(["calibrate", "underwater", "--simulated", "--quick", "--out", str(tmp_path / "P.json")])
    out, err = capsys.readouterr()
    assert rc == cli.EXIT_OK, err
    assert "881L underwater" in out
    assert calib.load_params(tmp_path / "P.json")["underwater"]["absorption_db_per_m"] > 0
