"""Exit 0 when a pytest run passed, or when every test that failed in it took its
pytest-xdist worker down with it (a native crash, as XLA's CPU compiler has been seen to
raise in a long-lived worker) and passes when run again in a fresh interpreter of its own.

    python .ci/rerun_crashed.py REPORT [pytest options]

REPORT is the file that `MVEM_FDI_CRASH_REPORT` named for the run (tests/conftest.py).
A test that fails by assertion or error is never run again: the exit is 1 at once."""

import json
import subprocess
import sys


def main(argv: list[str]) -> int:
    report_path, options = argv[0], argv[1:]
    try:
        with open(report_path) as f:
            report = json.load(f)
    except (OSError, ValueError) as e:
        print(f"rerun_crashed: no readable report at {report_path!r} ({e})")
        return 1
    crashed, failed = report["crashed"], report["failed"]
    if report["exitstatus"] == 0:
        return 0
    if failed or not crashed:
        print(f"rerun_crashed: exit status {report['exitstatus']}; {len(failed)} tests "
              f"failed without a crash: nothing is run again")
        return 1
    status = 0
    for nodeid in crashed:
        print(f"rerun_crashed: {nodeid} crashed its worker; running it again alone",
              flush=True)
        r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:xdist", "-o",
                            "addopts=", *options, nodeid])
        status = status or r.returncode
    return status


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
