"""Running `neuvol` in the test process, and the real data the CLI tests share (../shared/data)."""
from neuvol.core.cli import main

FUEL = "volumes/fuel_64x33x32_uint8.raw"
SMOKE = "sequences/smoke_plume/vdb/smoke_####_64x96x64.vdb"


def run(capsys, *argv):
    """(exit code, stdout, stderr) of one `neuvol` command."""
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err
