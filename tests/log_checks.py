"""Checks shared by the tests that write trial logs: every channel's schema is a real JSON
Schema and the messages validate against it, read with the ``mcap`` package's own reader
(what Foxglove and the ``mcap`` CLI see), not with the project's reader."""

from __future__ import annotations

import json
from collections import Counter

from jsonschema import Draft202012Validator
from mcap.reader import make_reader

from qbot_runtime.logs.schemas import CHANNELS


def check_log_schemas(path, every: int = 25) -> Counter:
    """Assert that every channel of the MCAP file at ``path`` has a non-empty, valid JSON
    Schema named like its title (the project's own for the channels it knows, never the
    permissive placeholder), and that the messages validate: the first 50 of each channel
    and every ``every``-th after. Returns the message count per channel."""
    counts: Counter = Counter()
    validators: dict[str, Draft202012Validator] = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.channels, f"{path}: no channels"
        for channel in summary.channels.values():
            schema = summary.schemas[channel.schema_id]
            assert schema.encoding == "jsonschema" and schema.data, channel.topic
            doc = json.loads(schema.data)
            Draft202012Validator.check_schema(doc)
            assert doc["title"] == schema.name, channel.topic
            if channel.topic in CHANNELS:
                assert schema.name == CHANNELS[channel.topic]["title"]
                assert doc.get("properties"), f"{channel.topic}: a schema without fields"
            validators[channel.topic] = Draft202012Validator(doc)
        for _schema, channel, message in reader.iter_messages(log_time_order=False):
            n = counts[channel.topic]
            counts[channel.topic] += 1
            if n < 50 or n % every == 0:
                errors = list(validators[channel.topic].iter_errors(json.loads(message.data)))
                assert not errors, f"{channel.topic} message {n}: {errors[0].message}"
    return counts
