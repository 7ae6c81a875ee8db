"""Reads an MCAP file with the standard `mcap` Python package; prints one JSON object:
{"topics": {topic: {"schema": name, "encoding": message_encoding, "messages": n}}}.

    python tests/reference/mcap_summary.py FILE.mcap

Run by tests/recording.rs to check that lidarfleet's recordings read with a standard reader.
"""
import json
import sys

from mcap.reader import make_reader


def main(path):
    topics = {}
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            entry = topics.setdefault(channel.topic, {"schema": schema.name if schema else None, "encoding": channel.message_encoding, "messages": 0})
            entry["messages"] += 1
            if channel.message_encoding == "json":
                json.loads(message.data)
    print(json.dumps({"topics": topics}))


if __name__ == "__main__":
    main(sys.argv[1])
