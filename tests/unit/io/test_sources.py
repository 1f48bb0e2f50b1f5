"""Which files a survey is: files, folders (their recognised files, sorted; a Humminbird
folder is one recording) and patterns, expanded in the library for shells that do not."""

import pytest

from jaxfusion.io.sources import survey_sources

TABLE = "time,lat,lon,depth\r\n1714543200,59.9,10.7,2.0\r\n"
NMEA = "$SDDBT,,f,2.0,M,,F*06\r\n"


@pytest.fixture
def survey(tmp_path):
    d = tmp_path / "day1"
    d.mkdir()
    (d / "b_line2.csv").write_text(TABLE)
    (d / "a_line1.csv").write_text(TABLE)
    (d / "c_sounder.log").write_text(NMEA)
    (d / "notes.txt").write_text("skipper: Ann\n")
    (d / ".hidden.csv").write_text(TABLE)
    son = d / "R00012"
    son.mkdir()
    (son / "B001.SON").write_bytes(b"\xc0\xde\xab\x21")
    (d / "empty").mkdir()
    return d


def test_a_folder_gives_its_recognised_files_sorted_and_says_what_it_skipped(survey):
    s = survey_sources(survey)
    assert [p.name for p in s.paths] == ["R00012", "a_line1.csv", "b_line2.csv", "c_sounder.log"]
    assert s.formats == ("humminbird", "table", "table", "nmea0183")
    assert sorted((p.split("/")[-1], why) for p, why in s.skipped) == [
        (".hidden.csv", "a hidden file"), ("empty", "a folder"), ("notes.txt", "not a sounding format")]


def test_a_humminbird_folder_is_one_recording(survey):
    s = survey_sources([survey / "R00012"])
    assert [p.name for p in s.paths] == ["R00012"] and s.formats == ("humminbird",)


def test_patterns_expand_sorted_and_a_file_named_twice_is_read_once(survey):
    s = survey_sources([str(survey / "*_line*.csv"), survey / "a_line1.csv"])
    assert [p.name for p in s.paths] == ["a_line1.csv", "b_line2.csv"]


def test_columns_make_every_file_a_table(survey):
    s = survey_sources([survey / "notes.txt"], columns="lat=0,lon=1,depth=2")
    assert s.formats == ("table",)


def test_what_names_no_recording_is_refused(survey, tmp_path):
    with pytest.raises(ValueError, match="path .*nowhere.csv does not exist"):
        survey_sources([tmp_path / "nowhere.csv"])
    with pytest.raises(ValueError, match=r"pattern .*\*.xyz matches no file"):
        survey_sources([str(survey / "*.xyz")])
    with pytest.raises(ValueError, match=r"folder .*empty holds no recording in a sounding format \(0 entries"):
        survey_sources([survey / "empty"])
    with pytest.raises(ValueError, match="notes.txt: not a sounding format"):
        survey_sources([survey / "notes.txt"])
    with pytest.raises(ValueError, match="paths must name at least one"):
        survey_sources([])
