"""Readers for recorded sonar and echo-sounder data (host side, NumPy in, NumPy out).

* :mod:`jaxfusion.io.humminbird`: Humminbird ``.DAT`` / ``.SON`` / ``.IDX`` recordings.
* :mod:`jaxfusion.io.nmea`: NMEA-0183 depth logs and canboat NMEA-2000 CSV.
"""
