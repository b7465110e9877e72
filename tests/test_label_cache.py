"""Labels parsed once per task (TaskGeometry.parsed_labels): the same contacts as a fresh
parse, a bad label refused every time, and a task with other supports parsing on its own."""

from __future__ import annotations

from dataclasses import replace

import pytest

from pbd.errors import LabelError
from pbd.task.contacts import _parse_contact, _parse_formation, parse_contact, parse_formation


def test_a_label_parsed_again_is_the_same_contact_as_a_fresh_parse(task):
    first = parse_contact("body.v0/bottom.e4", task)
    assert parse_contact("body.v0/bottom.e4", task) is first
    assert first == _parse_contact("body.v0/bottom.e4", task)
    state = "body.v0/bottom.e4+head.v2/top.e2"
    assert parse_formation(state, task) is parse_formation(state, task)
    assert parse_formation(state, task) == _parse_formation(state, task)
    assert len(parse_formation(state, task)) == 2


def test_a_bad_label_is_refused_every_time_it_is_parsed(task):
    for _ in range(2):
        with pytest.raises(LabelError):
            parse_contact("body.v0/nowhere.e4", task)
        with pytest.raises(LabelError):
            parse_formation("body.v0/bottom.e4+body.v0/bottom.e4", task)
    assert ("contact", "body.v0/nowhere.e4") not in task.parsed_labels


def test_a_task_without_a_support_does_not_see_another_task_s_parse_of_it(task):
    parse_contact("body.v0/bottom.e4", task)
    other = replace(task, supports=tuple(s for s in task.supports if s.name != "bottom"))
    with pytest.raises(LabelError):
        parse_contact("body.v0/bottom.e4", other)
