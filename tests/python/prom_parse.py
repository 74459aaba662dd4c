"""Parses Prometheus text exposition with the reference parser (prometheus_client).

JSON on stdin: {"texts": [str, ...]}. Prints, for each text, its samples as
[{"name", "labels", "value", "type"}] (the family's declared type); a text the parser refuses
fails the script.
"""

import json
import sys

from prometheus_client.parser import text_string_to_metric_families


def parse(text):
    out = []
    for family in text_string_to_metric_families(text):
        for s in family.samples:
            out.append({"name": s.name, "labels": s.labels, "value": s.value, "type": family.type})
    return out


print(json.dumps([parse(t) for t in json.load(sys.stdin)["texts"]]))
