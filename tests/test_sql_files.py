"""sql/: one object per file, named as the file, with its grain first; every file loaded, in one order."""

from __future__ import annotations

import re

from zsbr.storage import db

_CREATE = re.compile(r"^CREATE OR REPLACE (VIEW|MACRO) (\w+)", re.MULTILINE)


def test_every_sql_file_is_in_the_load_order_once():
    on_disk = sorted(str(p.relative_to(db.SQL_DIR)) for p in db.SQL_DIR.rglob("*.sql"))
    assert sorted(db.SQL_FILES) == on_disk
    assert len(set(db.SQL_FILES)) == len(db.SQL_FILES)


def test_each_file_creates_one_object_named_as_the_file_and_states_its_grain():
    for path in db.sql_files():
        text = path.read_text()
        assert [name for _, name in _CREATE.findall(text)] == [path.stem], path
        first = text.splitlines()[0]
        assert first.startswith(f"-- {path.stem}"), path
        if _CREATE.search(text).group(1) == "VIEW":
            assert "one row per" in first, path


def test_no_file_reads_an_object_loaded_after_it():
    """(A stored warehouse would hide such a file: it would bind to the previous version of the object.)"""
    names = [path.stem for path in db.sql_files()]
    for index, path in enumerate(db.sql_files()):
        body = re.sub(r"--.*", "", path.read_text())
        later = [name for name in names[index + 1 :] if re.search(rf"\b{name}\b", body)]
        assert not later, f"{path.name} reads {later}, loaded after it"
