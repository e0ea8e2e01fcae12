"""`zsbr models tiny --out DIR` (tiny random test models) and `zsbr models list` (the models table,
and per dataset, camera and model pair the embed settings recorded in embed_runs)."""

from __future__ import annotations

from zsbr.models.identity import TINY_MODELS_DIR


def register(subparsers, common) -> None:
    parser = subparsers.add_parser("models", help="model utilities: tiny random models, the models table")
    actions = parser.add_subparsers(dest="action", required=True, metavar="ACTION")
    tiny = actions.add_parser("tiny", parents=[common], help="write tiny random CLIP, OWL-ViT and OWLv2 (offline)")
    tiny.add_argument("--out", default=TINY_MODELS_DIR, help="directory to write clip/, owlvit/, owlv2/ into")
    tiny.set_defaults(func=run_tiny)
    listing = actions.add_parser(
        "list",
        parents=[common],
        help="show the models registered in the warehouse and the embed settings of their caches",
    )
    listing.set_defaults(func=run_list)


def run_tiny(args) -> int:
    from zsbr.models.tiny import write_tiny_models

    for family, path in write_tiny_models(args.out).items():
        print(f"{family:7s} {path}")
    print("tiny random weights: for tests and offline demos only, their scores mean nothing")
    return 0


def run_list(args) -> int:
    from zsbr.embed.runs import settings_summary
    from zsbr.storage import db
    from zsbr.storage.warehouse import Warehouse

    with db.read(Warehouse(args.warehouse)) as con:
        con.sql(
            "SELECT model_key, kind, name_or_path, embed_dim, image_size, is_tiny_random, created_at "
            "FROM models ORDER BY kind, model_key"
        ).show(max_width=200)
        settings = settings_summary(con)
        if settings.shape[0]:
            print("embed settings (table embed_runs; boxes = candidate boxes per frame):")
            settings.show(max_width=250)
        else:
            print("no embed runs recorded (table embed_runs)")
    return 0
