"""``nsres replay RUN`` and ``nsres eval RUN``: play a checkpoint's parent again.

    nsres replay RUN [--checkpoint best|latest|FILE] [--parent M] [--seed S] [--out FILE.mp4|.gif]
    nsres eval   RUN --episodes N [--checkpoint ...] [--parent M] [--seed S] [--json]

Both play the unperturbed θ of one parent exactly as an evaluation episode of the run does
(``common.playback.CheckpointPlayer``): the same env settings, VBN reference batch, greedy
actions and timestep limit, so an episode depends only on its seed. The default parent is
the checkpoint's one with the best evaluation return. ``eval`` plays seeds S, S+1, …, S+N−1
and reports the mean, max and (population) std of the return; ``replay`` plays seed S, so
its return equals the first episode of ``eval`` with the same seed.

``replay`` records the screen after reset and after every agent step, i.e. length + 1
frames, with the return so far written in a strip above the game: for Atari the ALE screen at
60 / frame_skip frames per second, for a gymnasium env the frame it draws in render mode
``rgb_array`` (the maze's own drawing; CartPole's needs pygame) at its ``render_fps``. MP4
uses OpenCV's mp4v codec, GIF uses pillow.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

import numpy as np

from common.limits import MAX_INT, MAX_TASKS
from services.args import error_line

if TYPE_CHECKING:  # the nsres parser imports this module: torch and OpenCV load on use
    import cv2
    from PIL import Image

    from common.episodes.rollout import EpisodeResult
    from common.playback import CheckpointPlayer

STRIP = 24
"""Height in pixels of the text strip above the (scaled) game screen."""


MAX_SCALE = 16
"""Largest --scale: a 16× frame is 3384 × 2560 pixels, already a large video."""


def configure(parser: argparse.ArgumentParser) -> None:
    """Arguments of nsres replay or nsres eval (one module serves both commands)."""
    from services.args import integer

    command = parser.prog.split()[-1]
    parser.add_argument("run", metavar="RUN", help="a run folder, e.g. runs/<run-id>")
    parser.add_argument(
        "--checkpoint",
        default="best",
        help="best, latest, or a checkpoint file (default: %(default)s)",
    )
    parser.add_argument("--parent", type=int, help="parent index (default: best eval return)")
    parser.add_argument(
        "--seed", type=integer(0, MAX_INT), default=0, help="episode seed (default: 0)"
    )
    if command == "eval":
        parser.add_argument(
            "--episodes",
            type=integer(1, MAX_TASKS),
            default=10,
            help=f"episodes, 1 to {MAX_TASKS} (default: 10)",
        )
        parser.add_argument("--json", action="store_true", help="one JSON object on stdout")
    else:
        parser.add_argument(
            "--out", help="FILE.mp4 or FILE.gif (default: RUN/replays/<checkpoint>-…-return<R>.mp4)"
        )
        parser.add_argument(
            "--scale",
            type=integer(1, MAX_SCALE),
            default=2,
            help=f"pixel scale, 1 to {MAX_SCALE} (default: 2)",
        )
        parser.add_argument(
            "--every", type=integer(1), default=1, help="keep every Nth frame (default: 1, all)"
        )


class FrameSink(Protocol):
    """Where annotated frames go."""

    def add(self, frame: np.ndarray) -> None:
        """Take one RGB frame."""

    def close(self) -> None:
        """Finish the file."""


class Mp4Sink:
    """An MP4 (mp4v) file written frame by frame with OpenCV."""

    def __init__(self, path: Path, fps: float) -> None:
        self.path, self.fps = path, fps
        self.writer: cv2.VideoWriter | None = None

    def add(self, frame: np.ndarray) -> None:
        """Append one RGB frame (opened on the first, when the size is known)."""
        import cv2

        if self.writer is None:
            height, width = frame.shape[:2]
            fourcc = cv2.VideoWriter.fourcc(*"mp4v")
            self.writer = cv2.VideoWriter(str(self.path), fourcc, self.fps, (width, height))
            if not self.writer.isOpened():
                raise OSError("OpenCV cannot open an mp4v video writer for it")
        self.writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))

    def close(self) -> None:
        """Flush and close the file."""
        if self.writer is not None:
            self.writer.release()


class GifSink:
    """A looping GIF; frames are kept palette-quantised until close."""

    def __init__(self, path: Path, fps: float) -> None:
        self.path, self.duration_ms = path, round(1000.0 / fps)
        self.frames: list[Image.Image] = []

    def add(self, frame: np.ndarray) -> None:
        """Keep one RGB frame (Atari screens have few colours: the palette is exact)."""
        from PIL import Image

        self.frames.append(Image.fromarray(frame).quantize(colors=256))

    def close(self) -> None:
        """Write every frame."""
        if self.frames:
            first, *rest = self.frames
            first.save(
                self.path, save_all=True, append_images=rest, duration=self.duration_ms, loop=0
            )


def annotate(rgb: np.ndarray, scale: int, text: str) -> np.ndarray:
    """The screen scaled up (nearest) under a black strip holding text."""
    import cv2

    screen = np.repeat(np.repeat(rgb, scale, axis=0), scale, axis=1)
    frame = np.zeros((screen.shape[0] + STRIP, screen.shape[1], 3), np.uint8)
    frame[STRIP:] = screen
    cv2.putText(frame, text, (4, STRIP - 7), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1)
    return frame


def _player(args: argparse.Namespace) -> CheckpointPlayer:
    """The checkpoint player the arguments name (errors become SystemExit messages)."""
    from common.playback import CheckpointPlayer
    from common.storage.checkpoint import CheckpointError

    try:
        return CheckpointPlayer(args.run, args.checkpoint, args.parent)
    except (CheckpointError, OSError, ValueError) as err:
        print(f"nsres {args.command}: {error_line(err)}", file=sys.stderr)
        raise SystemExit(2) from None


def _describe(player: CheckpointPlayer) -> str:
    """'run X, best.pt (generation G), parent M'."""
    return (
        f"run {player.config.run.run_id}, {player.checkpoint.name}"
        f" (generation {player.state.generation}), parent {player.parent}"
    )


def run_replay(args: argparse.Namespace) -> int:
    """Play one episode and write it as MP4 or GIF."""
    out = Path(args.out) if args.out else None
    if out is not None and out.suffix.lower() not in (".mp4", ".gif"):
        print(f"nsres replay: --out must end in .mp4 or .gif, got {out}", file=sys.stderr)
        return 2
    player = _player(args)
    name = Path(args.checkpoint).stem
    target = out or Path(args.run) / "replays" / f"{name}-p{player.parent}-seed{args.seed}.mp4"
    folder = target.parent.exists()
    try:
        check_writable(target)  # before the episode, which may take minutes
        result, kept, target = _record(player, args, target, rename=out is None)
    except OSError as err:
        hint = "; give --out FILE.mp4 in a folder you can write" if out is None else ""
        print(f"nsres replay: cannot write {target}: {err.strerror or err}{hint}", file=sys.stderr)
        return 1
    except ValueError as err:  # an env that cannot draw its frames, or breaks its API
        if not folder:
            target.parent.rmdir()
        from common.episodes.envs import CannotDraw

        hint = "; nsres eval plays it without frames" if isinstance(err, CannotDraw) else ""
        print(f"nsres replay: {err}{hint}", file=sys.stderr)
        return 2
    print(f"{_describe(player)}, seed {args.seed}")
    print(f"return {result.episode_return:g} in {result.length} steps")
    print(f"wrote {target} ({kept} frames, {player.frame_rate:g} fps)")
    return 0


def check_writable(target: Path) -> None:
    """Raise OSError unless target can be written: its folder is made if missing, and the
    file opened for appending (so nothing in it is lost), then removed if it is new; so is
    the partial file beside it that the video goes to until it is whole (``partial``)."""
    existed = target.exists()
    target.parent.mkdir(parents=True, exist_ok=True)
    with open(target, "ab"):
        pass
    if not existed:
        target.unlink()
    with open(partial(target), "wb"):
        pass
    partial(target).unlink()


def partial(target: Path) -> Path:
    """Where the video of target is written until its episode is over: a hidden file beside
    it, of this process, with its suffix (which tells OpenCV and pillow the format)."""
    return target.with_name(f".{target.stem}.partial-{os.getpid()}{target.suffix}")


def _record(
    player: CheckpointPlayer, args: argparse.Namespace, target: Path, rename: bool
) -> tuple[EpisodeResult, int, Path]:
    """Play the episode into target: (its result, frames kept, the file written), the
    return added to the file's name if rename. The video is written to a partial file
    renamed over target once the episode is whole: an error or Ctrl-C removes it, leaving
    no cut video that looks complete, and an existing target as it was."""
    temporary = partial(target)
    try:
        result, kept = _play_into(player, args, temporary)
        if rename:  # the default name carries the return
            target = target.with_name(
                f"{target.stem}-return{result.episode_return:g}{target.suffix}"
            )
        temporary.replace(target)
    except BaseException:  # KeyboardInterrupt too
        temporary.unlink(missing_ok=True)
        raise
    return result, kept, target


def _play_into(
    player: CheckpointPlayer, args: argparse.Namespace, path: Path
) -> tuple[EpisodeResult, int]:
    """Play the episode into the video file at path: its result and the frames kept."""
    fps = player.frame_rate
    sink: FrameSink = GifSink(path, fps) if path.suffix.lower() == ".gif" else Mp4Sink(path, fps)
    count = {"seen": 0, "kept": 0}

    def on_frame(rgb: np.ndarray, so_far: float) -> None:
        if count["seen"] % args.every == 0:
            text = f"return {so_far:g}  step {count['seen']}"
            sink.add(annotate(rgb, args.scale, text))
            count["kept"] += 1
        count["seen"] += 1

    try:
        result = player.play(args.seed, on_frame)
    finally:
        sink.close()
    return result, count["kept"]


def episode_stats(returns: list[float]) -> dict[str, float]:
    """Mean, max and population std (ddof = 0) of returns."""
    values = np.asarray(returns, dtype=np.float64)
    return {"mean": float(values.mean()), "max": float(values.max()), "std": float(values.std())}


def run_eval(args: argparse.Namespace) -> int:
    """Play --episodes episodes with seeds S..S+N-1 and report the return's statistics."""
    if args.seed + args.episodes - 1 > MAX_INT:
        print(f"nsres eval: the seeds --seed S .. S + --episodes - 1 must be <= {MAX_INT}",
              file=sys.stderr)  # fmt: skip
        return 2
    player = _player(args)
    seeds = list(range(args.seed, args.seed + args.episodes))
    results = [player.play(seed) for seed in seeds]
    returns = [r.episode_return for r in results]
    stats = episode_stats(returns)
    if args.json:
        record = {
            "run": player.config.run.run_id,
            "checkpoint": str(player.checkpoint),
            "generation": player.state.generation,
            "parent": player.parent,
            "seeds": seeds,
            "returns": returns,
            "lengths": [r.length for r in results],
            **stats,
        }
        print(json.dumps(record))
        return 0
    print(f"{_describe(player)}: {len(seeds)} episodes, seeds {seeds[0]}..{seeds[-1]}")
    print(
        f"return mean {stats['mean']:.6g}  max {stats['max']:.6g}  std {stats['std']:.6g}"
        f"  (mean length {math.fsum(r.length for r in results) / len(results):.1f} steps)"
    )
    return 0


def run(args: argparse.Namespace) -> int:
    """nsres replay or nsres eval, by the command's name."""
    return run_eval(args) if args.command == "eval" else run_replay(args)
