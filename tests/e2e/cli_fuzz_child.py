"""Runs many CLI invocations in one process under a memory limit and reports each outcome (the fuzz test's child).

Reads ``{"limit_bytes": N, "cases": [[argv...], ...]}`` as JSON on stdin; writes one JSON line per case:
``{"code": int | null, "err": stderr text, "escaped": "ExcType: message" | null}``. ``escaped`` is an exception
that came out of the dispatcher: the traceback a user would have seen.
"""

from __future__ import annotations

import contextlib
import io
import json
import resource
import sys


def main() -> None:
    job = json.load(sys.stdin)
    limit = int(job["limit_bytes"])
    resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
    from runtime.cli import dispatch  # after the limit: the imports count against it too

    out = sys.stdout
    for argv in job["cases"]:
        err, std = io.StringIO(), io.StringIO()
        code: int | None = None
        escaped = None
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(std):
            try:
                code = dispatch(argv)
            except SystemExit as exc:  # argparse --help and the like; never expected here
                escaped = f"SystemExit: {exc.code}"
            except BaseException as exc:  # noqa: BLE001 - every escape is what the test looks for
                escaped = f"{type(exc).__name__}: {str(exc)[:300]}"
        out.write(json.dumps({"code": code, "err": err.getvalue()[-2000:], "escaped": escaped}) + "\n")
        out.flush()


if __name__ == "__main__":
    main()
