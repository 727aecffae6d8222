"""The docs' sample outputs, drawn from real runs: ``python docs/samples.py [readme|example]``.

``readme`` (the default):

It runs the quickstart (``nsres run``, 2 workers, on a free loopback port) in a scratch
folder, and while it runs asks ``nsres status`` and ``nsres spy`` about it. It writes what
they printed to ``docs/samples/*.txt`` and puts the same text into the README between its
``<!-- sample:NAME -->`` and ``<!-- /sample -->`` marks. tests/test_docs.py checks that the
README's samples are these files, so a sample is never edited by hand.

``example``: the small sweep of docs/experiments.md ("A real example"), then ``nsres plot``
into ``docs/img/frostbite-tiny-*.png`` and ``nsres report`` into the page's marked table.
"""

from __future__ import annotations

import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SAMPLES = ROOT / "docs" / "samples"
README = ROOT / "README.md"
EXPERIMENTS = ROOT / "docs" / "experiments.md"
EXAMPLE_SWEEP = [
    "--preset", "quickstart", "--set", "env.timestep_limit=250", "--set",
    "strategy.population=16", "--generations", "10", "--seeds", "0,1", "--k", "10",
    "--workers", "2", "--out-dir", "runs",
]  # fmt: skip
MARK = re.compile(
    r"(<!-- sample:(?P<name>[a-z]+) -->\n```text\n)(?P<body>.*?)(```\n<!-- /sample -->)", re.S
)


def nsres(*args: str, cwd: Path, timeout: float = 120.0) -> str:
    """The output of one nsres command (stdout, then stderr)."""
    done = subprocess.run([sys.executable, "-m", "services.cli", *args], cwd=cwd,
                          capture_output=True, text=True, timeout=timeout)  # fmt: skip
    return done.stdout + done.stderr


def run_quickstart(scratch: Path) -> dict[str, str]:
    """Run the quickstart; the run's first lines, a status and two spy lines taken during it."""
    from services.processes import free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    log = scratch / "run.log"
    with open(log, "w") as out:
        run = subprocess.Popen(
            [sys.executable, "-m", "services.cli", "run", "--workers", "2", "--no-progress",
             "--listen", endpoint],
            cwd=scratch, stdout=out, stderr=subprocess.STDOUT,
        )  # fmt: skip
        while " gen   1 " not in log.read_text():
            if run.poll() is not None:
                raise SystemExit(f"the quickstart ended early:\n{log.read_text()}")
            time.sleep(1.0)
        client = ["--mode", "client", "--connect", endpoint]
        status = nsres("status", *client, cwd=scratch)
        for _ in range(30):  # a status with some of the generation's returns in it
            if "none yet" not in status:
                break
            time.sleep(1.0)
            status = nsres("status", *client, cwd=scratch)
        spy = nsres("spy", *client, "--no-liveliness", "--count", "2", "--duration", "60",
                    cwd=scratch)  # fmt: skip
        if run.wait(timeout=3600) != 0:
            raise SystemExit(f"the quickstart failed:\n{log.read_text()}")
    lines = log.read_text().splitlines()
    first = [line for line in lines if " run quickstart-" in line or " gen " in line][:3]
    last = next(line for line in lines if " finished: " in line)
    return {
        "run": "\n".join([*first, "…", last]) + "\n",
        "status": status,
        "spy": "".join(
            line[:220] + ("…" if len(line) > 220 else "") + "\n" for line in spy.splitlines()[:2]
        ),
    }


def put_into(page: Path, samples: dict[str, str]) -> None:
    """Replace each marked sample of page with its new text."""

    def body(match: re.Match[str]) -> str:
        name = match["name"]
        return match[1] + samples[name] + match[4] if name in samples else match[0]

    page.write_text(MARK.sub(body, page.read_text()))


def run_example(scratch: Path) -> dict[str, str]:
    """The small KNN and LID sweep, its figures copied to docs/img/, and its report."""
    for kind in ("knn", "lid"):
        out = nsres("sweep", *EXAMPLE_SWEEP, "--set", f"novelty.kind={kind}", "--name",
                    f"fb-{kind}", cwd=scratch, timeout=7200)  # fmt: skip
        if "failed" in out.split("sweep:")[-1]:
            raise SystemExit(out)
    nsres("plot", "runs", "--out", "plots", cwd=scratch)
    for name in ("scores", "novelty"):
        (ROOT / "docs" / "img" / f"frostbite-tiny-{name}.png").write_bytes(
            (scratch / "plots" / f"{name}.png").read_bytes()
        )
    report = nsres("report", "runs", cwd=scratch)
    return {"report": report.split("\n\n")[0].strip() + "\n"}


def write(samples: dict[str, str], page: Path) -> None:
    """Keep the samples in docs/samples/ and put them into page."""
    SAMPLES.mkdir(exist_ok=True)
    for name, text in samples.items():
        (SAMPLES / f"{name}.txt").write_text(text)
    put_into(page, samples)
    print(f"wrote {', '.join(sorted(samples))} to {SAMPLES} and {page.name}")


def main() -> None:
    """Run what argv names and write its samples."""
    what = sys.argv[1] if len(sys.argv) > 1 else "readme"
    with tempfile.TemporaryDirectory() as scratch:
        if what == "example":
            write(run_example(Path(scratch)), EXPERIMENTS)
        else:
            write(run_quickstart(Path(scratch)), README)


if __name__ == "__main__":
    main()
