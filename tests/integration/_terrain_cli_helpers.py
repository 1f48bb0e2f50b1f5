"""What the terrain CLI tests share: NMEA sentences with their checksum, ddmm angles, and
``jaxfusion terrain`` run as a user types it."""

from jaxfusion import cli


def nmea(body):
    """``$BODY*CS`` with the XOR checksum NMEA-0183 puts after the body."""
    c = 0
    for ch in body:
        c ^= ord(ch)
    return f"${body}*{c:02X}"


def ddmm(v, width):
    """Degrees as NMEA's ``ddmm.mmmm`` (``width`` 2) or ``dddmm.mmmm`` (3)."""
    deg = int(v)
    return f"{deg:0{width}d}{(v - deg) * 60:07.4f}"


def run(capsys, *argv):
    """``jaxfusion terrain ARGV``: exit code, stdout, stderr."""
    rc = cli.main(["terrain", *map(str, argv)])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err
