"""benchmarks/hostile_inputs.py: its cheapest cases, run in this process, report the outcomes the limits promise."""
from __future__ import annotations

import importlib.util
import struct
import sys
import zlib
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "hostile_inputs.py"


@pytest.fixture(scope="module")
def script():
    spec = importlib.util.spec_from_file_location("hostile_inputs", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up there
    spec.loader.exec_module(module)
    yield module
    sys.modules.pop(spec.name, None)


def test_the_60000_square_png_is_65_bytes_and_reported_as_image_too_large(script):
    payload = script.png_claiming(60000, 60000)
    # signature 8 + IHDR (4 length + 4 type + 13 + 4 CRC) + IDAT (12 + zlib of nothing, 8) + IEND 12
    assert len(payload) == 8 + 25 + 20 + 12 == 65
    assert struct.unpack(">II", payload[16:24]) == (60000, 60000)
    assert zlib.crc32(payload[12:29]) == struct.unpack(">I", payload[29:33])[0]
    row = script.run_case("png_ihdr_60000")
    assert row["case"] == "png_ihdr_60000" and row["input_size"] == "65 B"
    assert row["outcome"].startswith("drop image_too_large: ")
    assert "60000x60000 = 3600000000 pixels" in row["outcome"] and "33000000" in row["outcome"]
    assert row["peak_rss_mib"] >= row["baseline_rss_mib"] > 0 and row["seconds"] >= 0


def test_the_tf_cycle_is_refused_and_the_tree_still_answers(script):
    row = script.run_case("tf_cycle")
    assert row["input_size"] == "3 transforms"
    assert row["outcome"].startswith("TransformRefusedError cycle: the transform camera -> map would close a loop")
    assert row["outcome"].endswith("map->camera still 1.5 m")  # 1.0 m (map -> odom) + 0.5 m (odom -> camera)


def test_the_three_level_schema_is_refused_by_the_object_bound_and_the_table_shows_it(script):
    row = script.run_case("schema_200x200x200")
    assert row["outcome"] == "read 1 messages (/good); skipped object_limit 1"
    table = script.table([row]).splitlines()
    assert table[0].startswith("| case | input | input size | outcome | peak RSS MiB | added over baseline MiB |")
    cells = [c.strip() for c in table[2].strip("|").split("|")]
    assert cells[:4] == ["schema_200x200x200", "schema B[200] -> C[200] -> D[200] -> uint8[0]", row["input_size"],
                         row["outcome"]]
    assert float(cells[5]) == pytest.approx(row["peak_rss_mib"] - row["baseline_rss_mib"], abs=0.06)
