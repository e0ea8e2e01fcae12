"""`zsbr task add|list|show|remove`, `zsbr sequence add|list|show|remove`, `zsbr retrieve TASK
--dataset D` (or a sequence), `zsbr report TASK --dataset D` (or a sequence)."""

from __future__ import annotations

from zsbr import catalog
from zsbr.config import config_fields
from zsbr.errors import ZsbrError
from zsbr.flags import add_flags
from zsbr.retrieve.retrieve import RetrieveConfig
from zsbr.retrieve.tasks import CROPS, NO_DETECTION_RULES, UNITS
from zsbr.storage import db
from zsbr.storage.warehouse import Warehouse


def register(subparsers, common) -> None:
    task = subparsers.add_parser("task", parents=[common], help="manage retrieval tasks (prompts and rules)")
    actions = task.add_subparsers(dest="action", required=True, metavar="ACTION")
    add = actions.add_parser("add", parents=[common], help="add a user task")
    add.add_argument("name")
    add.add_argument("--detect", action="append", required=True, help="detection prompt (repeat: ensemble)")
    add.add_argument("--success", action="append", required=True, help="prompt describing success (repeat: ensemble)")
    add.add_argument("--failure", action="append", required=True, help="prompt describing failure (repeat: ensemble)")
    add.add_argument("--detector", default=None, help="detector name or directory (default: the catalog's)")
    add.add_argument("--clip", default=None, help="CLIP name or directory (default: the catalog's)")
    add.add_argument(
        "--threshold",
        type=float,
        default=None,
        help="detection score threshold (default: 0 for an OWLv2 detector, else 0.1)",
    )
    add.add_argument("--frame-rule", default=None, help="last (default) | mean_last:N | max")
    add.add_argument("--camera", default=None, help="camera to score (default: the dataset's only one)")
    add.add_argument(
        "--crop", default=None, choices=CROPS, help="box (default) | whole: ablation, CLIP on the whole frame"
    )
    add.add_argument(
        "--no-detection-rule",
        default=None,
        choices=NO_DETECTION_RULES,
        help="what an undetected frame means: failure (default) | whole_image (the paper's early variant)",
    )
    add.add_argument(
        "--unit",
        default=None,
        choices=UNITS,
        help="what `zsbr retrieve` returns: episode (default) | segment (runs where success holds) | prefix "
        "(each episode up to its first success)",
    )
    add.add_argument(
        "--smooth-frames",
        type=int,
        default=None,
        help="success holds where the mean margin of this many cached frames around a frame is > 0 (default 1)",
    )
    add.add_argument(
        "--enter-margin", type=float, default=None, help="a segment starts above this smoothed margin (default 0)"
    )
    add.add_argument(
        "--exit-margin",
        type=float,
        default=None,
        help="... and ends below this one (default 0; at most --enter-margin)",
    )
    add.add_argument("--min-frames", type=int, default=None, help="shortest segment, in cached frames (default 1)")
    add.add_argument("--replace", action="store_true", help="overwrite a user task of the same name")
    add.set_defaults(func=run_task)
    add_name_actions(actions, common, run_task, "catalog and user tasks", "one task", "a user task")

    sequence = subparsers.add_parser(
        "sequence", parents=[common], help="manage sub-goal sequences (ordered tasks, aligned over each episode)"
    )
    steps = sequence.add_subparsers(dest="action", required=True, metavar="ACTION")
    add_sequence = steps.add_parser("add", parents=[common], help="add a user sequence")
    add_sequence.add_argument("name")
    add_sequence.add_argument(
        "--subgoal", action="append", required=True, help="a sub-goal's task, in order (repeat: two or more)"
    )
    add_sequence.add_argument("--replace", action="store_true", help="overwrite a user sequence of the same name")
    add_sequence.set_defaults(func=run_sequence)
    add_name_actions(
        steps, common, run_sequence, "catalog and user sequences", "one sequence and its sub-goals", "a user sequence"
    )

    retrieve = subparsers.add_parser(
        "retrieve", parents=[common], help="retrieve a task's successful episodes (or a sequence's sub-goal spans)"
    )
    add_flags(retrieve, RetrieveConfig)
    retrieve.add_argument("--metrics", action="store_true", help="print accuracy, precision, recall, F1")
    retrieve.add_argument(
        "--truth",
        metavar="COLUMN[,COLUMN...]",
        help="boolean steps column(s) with per-step truth (e.g. the simulator's stage_in_bin): print how the "
        "success curve and segments agree with it (a sequence: one column per sub-goal, in order)",
    )
    retrieve.set_defaults(func=run_retrieve)

    report = subparsers.add_parser(
        "report", parents=[common], help="write an HTML page to inspect a retrieval (or a search: --search)"
    )
    report.add_argument(
        "task", nargs="?", help="the task whose retrieval on --dataset to show (or a sequence: its sub-goal spans)"
    )
    report.add_argument("--dataset", help="the dataset retrieved from (with TASK)")
    report.add_argument("--search", metavar="SEARCH_ID", help="show this search's hits instead (searches.search_id)")
    report.add_argument("--out", required=True, help="HTML file to write")
    report.add_argument(
        "--gallery",
        type=int,
        default=6,
        help="episodes shown at each end of the margin order (a sequence: of how far episodes got)",
    )
    report.set_defaults(func=run_report)


def add_name_actions(actions, common, func, listed: str, shown: str, removed: str) -> None:
    """The `list`, `show NAME` and `remove NAME` actions of a catalog-and-user registry."""
    for name, text in (("list", f"list {listed}"), ("show", f"show {shown}"), ("remove", f"remove {removed}")):
        parser = actions.add_parser(name, parents=[common], help=text)
        if name != "list":
            parser.add_argument("name")
        parser.set_defaults(func=func)


def run_task(args) -> int:
    from zsbr.retrieve import tasks

    warehouse = Warehouse(args.warehouse)
    con = db.connect(warehouse, read_only=args.action in ("list", "show"))
    try:
        if args.action == "add":
            given = config_fields(
                tasks.Task,
                args,
                exclude=("origin",),
                detect_prompts=args.detect,
                success_prompts=args.success,
                failure_prompts=args.failure,
            )
            task = tasks.Task(**catalog.with_defaults(given))
            tasks.add_task(con, task, replace=args.replace)
            print(f"added task {task.name} (its prompts are embedded by its first `zsbr retrieve`)")
            print(task.describe())
        elif args.action == "list":
            for task in tasks.list_tasks(con):
                print(f"{task.name:<24} {task.origin:<8} detect {' | '.join(task.detect_prompts)!r}")
        elif args.action == "show":
            print(tasks.get_task(con, args.name).describe())
        else:
            removed = tasks.remove_task(con, args.name)
            print(f"removed task {args.name} and its {removed} retrieval row(s)")
    finally:
        con.close()
    return 0


def run_sequence(args) -> int:
    from zsbr.retrieve import sequences

    con = db.connect(Warehouse(args.warehouse), read_only=args.action in ("list", "show"))
    try:
        if args.action == "add":
            sequence = sequences.Sequence(args.name, tuple(args.subgoal))
            sequences.add_sequence(con, sequence, replace=args.replace)
            print(f"added sequence {sequence.describe()}")
        elif args.action == "list":
            for sequence in sequences.list_sequences(con):
                print(sequence.describe())
        elif args.action == "show":
            sequence = sequences.find_sequence(con, args.name)
            if sequence is None:
                raise ZsbrError(f"no sequence {args.name!r} (`zsbr sequence list` shows them)")
            print(sequence.describe())
            for position, task in enumerate(sequences.subgoal_tasks(con, sequence), 1):
                print(f"{position}. " + task.describe().replace("\n", "\n   "))
        else:
            removed = sequences.remove_sequence(con, args.name)
            print(f"removed sequence {args.name} and its {removed} span row(s)")
    finally:
        con.close()
    return 0


def run_retrieve(args) -> int:
    from zsbr.retrieve.metrics import format_metrics, retrieval_metrics
    from zsbr.retrieve.retrieve import run_retrieval
    from zsbr.retrieve.sequences import find_sequence, retrieve_sequence
    from zsbr.retrieve.truth import curve_metrics, format_truth_metrics, sequence_metrics, truth_columns

    config = RetrieveConfig(**config_fields(RetrieveConfig, args))
    warehouse = Warehouse(args.warehouse)
    with db.read(warehouse) as con:  # a bad --truth ends here, before any work
        sequence = find_sequence(con, config.task)
        expected = f"sequence {sequence.name}'s sub-goals" if sequence else f"task {config.task}"
        count = len(sequence.subgoals) if sequence else 1
        columns = truth_columns(con, config.dataset, args.truth, count, expected) if args.truth else []
    print(retrieve_sequence(warehouse, sequence, config) if sequence else run_retrieval(warehouse, config))
    with db.read(warehouse) as con:
        if columns and sequence:
            print(format_truth_metrics(sequence_metrics(con, sequence, config.dataset, columns)))
        elif columns:
            print(format_truth_metrics(curve_metrics(con, config.task, config.dataset, columns[0])))
        if args.metrics and not sequence:
            print(format_metrics(retrieval_metrics(con, config.task, config.dataset)))
    return 0


def run_report(args) -> int:
    from zsbr.retrieve.report import write_report
    from zsbr.retrieve.report_time import write_sequence_report
    from zsbr.retrieve.sequences import find_sequence

    if (args.search is None) == (args.task is None) or (args.task is not None) != (args.dataset is not None):
        raise ZsbrError("zsbr report: give TASK --dataset DATASET (a retrieval) or --search SEARCH_ID (a search)")
    with db.read(Warehouse(args.warehouse)) as con:
        if args.search is not None:
            from zsbr.search.gallery import write_search_page

            path = write_search_page(con, args.search, args.out)
        elif (sequence := find_sequence(con, args.task)) is not None:
            path = write_sequence_report(con, sequence, args.dataset, args.out, gallery=args.gallery)
        else:
            path = write_report(con, args.task, args.dataset, args.out, gallery=args.gallery)
    print(f"wrote {path}")
    return 0
