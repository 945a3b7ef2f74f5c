"""``cliport demos`` and ``cliport data`` sub-commands."""
from __future__ import annotations

import argparse
import json
import sys

from cliport.cli_util import add_data_root, add_subcommand, command_parser


def _parse_option(text: str) -> tuple[str, object]:
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"--env-option expects KEY=VALUE, got {text!r}")
    try:
        return key, json.loads(value)
    except json.JSONDecodeError:
        return key, value


def demos_main(argv: list[str]) -> int:
    parser = command_parser(
        "cliport demos",
        "Generate oracle demonstrations into ROOT/<task>-<split>/ (parallel, resumable: rerun the same "
        "command to continue an interrupted run, or with a larger --episodes to add episodes).",
        ["cliport demos --task put-block-in-bowl-seen-colors --split train --episodes 100 --data data --workers 4"],
    )
    parser.add_argument("--task", required=True, help="task name, e.g. put-block-in-bowl-seen-colors")
    parser.add_argument("--split", required=True, choices=("train", "val", "test"))
    parser.add_argument("--episodes", type=int, required=True, metavar="N",
                        help="number of successful episodes the dataset holds when done")
    add_data_root(parser, "the dataset goes to ROOT/<task>-<split>/", required=True)
    parser.deprecate("--n", "--episodes")
    parser.deprecate("--out", "--data")
    parser.add_argument("--workers", type=int, default=1, help="parallel worker processes (default 1)")
    parser.add_argument("--cameras", action="store_true", help="also store the raw camera images")
    parser.add_argument("--max-consecutive-failures", type=int, default=50)
    parser.add_argument("--max-failures", type=int, default=None, help="default max(100, 2*N)")
    parser.add_argument("--renderer", choices=("tiny", "egl", "auto"), default=None,
                        help="default: TinyRenderer, the original benchmark's images ($CLIPORT_RENDERER names another); "
                             "egl renders about 5x faster with other shading (docs/deviations.md); recorded in the manifest")
    parser.add_argument("--env-option", action="append", default=[], type=_parse_option, metavar="KEY=VALUE",
                        help="extra keyword for cliport.envs.make (VALUE parsed as JSON when it can be)")
    parser.add_argument("--env-factory", default=None, metavar="MODULE:FUNCTION",
                        help="build environments with FUNCTION(task, split, **options) instead of cliport.envs.make")
    parser.add_argument("--no-progress", action="store_true")
    from cliport.backends import add_arguments as add_backend_arguments

    add_backend_arguments(parser)
    args = parser.parse_args(argv)

    from cliport.data.demos import GenerationError, generate
    from cliport.errors import CliportError

    env_options = dict(args.env_option)
    if args.renderer is not None:
        if "renderer" in env_options and env_options["renderer"] != args.renderer:
            parser.error(f"--renderer {args.renderer} and --env-option renderer={env_options['renderer']} disagree")
        env_options["renderer"] = args.renderer

    try:
        rep = generate(
            args.task,
            args.split,
            args.episodes,
            args.data,
            workers=args.workers,
            cameras=args.cameras,
            env_options=env_options,
            env_factory=args.env_factory,
            max_consecutive_failures=args.max_consecutive_failures,
            max_failures=args.max_failures,
            progress=not args.no_progress,
            backend=args.backend, address=args.address, max_retries=args.max_retries,
        )
    except (GenerationError, CliportError, ValueError) as e:  # CliportError: the backend (no Ray, no cluster)
        print(f"cliport demos: error: {e}", file=sys.stderr)
        return 1
    print(json.dumps({"path": str(rep.path), "episodes": rep.n_episodes, "new": rep.n_new,
                      "failures": rep.n_failures, "attempts": rep.n_attempts}))
    return 0


def data_main(argv: list[str]) -> int:
    parser = command_parser(
        "cliport data", "Inspect or verify dataset folders.",
        ["cliport data verify data", "cliport data info data/put-block-in-bowl-seen-colors-train"])
    sub = parser.add_subparsers(dest="cmd", required=True)
    p_verify = add_subcommand(sub, "verify", "read every episode and check it against the manifest",
                              ["cliport data verify data/put-block-in-bowl-seen-colors-val"])
    p_verify.add_argument("dir", help="a dataset folder, or a data root holding several")
    p_info = add_subcommand(sub, "info", "summarise a dataset folder (or every folder of a data root)",
                            ["cliport data info data"])
    p_info.add_argument("dir", help="a dataset folder, or a data root holding several")
    args = parser.parse_args(argv)

    from cliport.data.episode import EpisodeError
    from cliport.data.manifest import dataset_info, find_datasets, verify_dataset

    folders = find_datasets(args.dir)
    if not folders:
        print(f"cliport data: error: {args.dir}: no manifest.json here or in its sub-folders", file=sys.stderr)
        return 1
    if args.cmd == "info":
        status = 0
        for f in folders:
            try:
                print(json.dumps(dataset_info(f)))
            except EpisodeError as e:
                print(f"cliport data: error: {e}", file=sys.stderr)
                status = 1
        return status
    bad = 0
    for f in folders:
        res = verify_dataset(f)
        for problem in res.problems:
            print(f"error: {problem}", file=sys.stderr)
        state = "ok" if res.ok else f"{len(res.problems)} problem(s)"
        print(f"{f}: {res.n_episodes} episodes, {res.n_steps} steps, {res.n_bytes} bytes: {state}")
        bad += not res.ok
    return 1 if bad else 0
