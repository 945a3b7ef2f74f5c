"""``cliport tasks``: list the simulated tasks."""
from __future__ import annotations

import json

from cliport.cli_util import command_parser


def main(argv: list[str]) -> int:
    parser = command_parser("cliport tasks", "List the simulated tasks with their settings.",
                            ["cliport tasks --json"])
    parser.add_argument("--json", action="store_true", help="one JSON object per line instead of a table")
    args = parser.parse_args(argv)
    from .tasks import get_task, list_tasks

    rows = []
    for task_id in list_tasks():
        cls, options = get_task(task_id)
        rows.append({
            "task": task_id,
            "max_steps": int(cls.max_steps),
            "primitive": cls.primitive,
            "end_effector": cls.ee,
            "options": options,
        })
    if args.json:
        for row in rows:
            print(json.dumps(row, sort_keys=True))
        return 0
    width = max([len("task")] + [len(r["task"]) for r in rows])
    print(f"{'task':<{width}}  max_steps  primitive   end_effector")
    for r in rows:
        print(f"{r['task']:<{width}}  {r['max_steps']:>9}  {r['primitive']:<10}  {r['end_effector']}")
    print(f"\n{len(rows)} tasks (max_steps is the class default; some tasks set it per episode at reset)")
    return 0
