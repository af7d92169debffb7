"""A text query and an object listing read in one transaction each (``MapReader.together``): one BEGIN and one
COMMIT round trip per request instead of one per query, with the same answers as query by query."""

from __future__ import annotations

from typing import Any

import pytest

from service.api import models, queries
from service.errors import NotFound
from service.runtime import TextEncoders
from service.store.models import ObjectQuery, Sphere
from service.store.reader import MapReader
from tests.api.conftest import FakeTextEncoder


class _Counting:
    """A READ session that counts its transactions (``execute_read`` calls) and passes them on."""

    def __init__(self, session: Any) -> None:
        self.session, self.transactions = session, 0

    def execute_read(self, work: Any) -> Any:
        self.transactions += 1
        return self.session.execute_read(work)


@pytest.fixture
def counted(runtime: Any) -> Any:
    with runtime.read_session() as session:
        yield _Counting(session)


def test_text_query_and_object_listing_take_one_transaction_each(counted: _Counting, seeded: Any) -> None:
    reader = MapReader(counted)  # type: ignore[arg-type]
    encoders = TextEncoders(factory=lambda name: FakeTextEncoder())
    try:
        text = models.TextQuery(text="a red mug", top_k=2)
        result = queries.text_query(reader, encoders, seeded.map_id, text)
    finally:
        encoders.close()
    assert counted.transactions == 1 and result.hits[0].object.id == seeded.mug
    q = ObjectQuery(near=Sphere((0.0, 0.0, 0.0), 100.0), limit=2)
    page = reader.objects_page(seeded.map_id, q)
    assert counted.transactions == 2 and page.total == 4 and len(page.objects) == 2
    # The same page query by query: the spec, then the page (two transactions).
    alone = reader.objects(seeded.map_id, q)
    assert counted.transactions == 4 and alone == list(page.objects)


def test_an_error_inside_the_transaction_is_raised_as_is_and_the_reader_reads_on(
    counted: _Counting, seeded: Any
) -> None:
    reader = MapReader(counted)  # type: ignore[arg-type]
    with pytest.raises(NotFound, match="no map with id 'no-such-map'"):
        reader.objects_page("no-such-map", ObjectQuery())
    assert counted.transactions == 1  # not retried: a domain error is not transient
    assert reader.get_map(seeded.map_id).map_id == seeded.map_id  # outside ``together`` again
    assert counted.transactions == 2
