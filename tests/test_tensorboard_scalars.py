"""reporting.results.RunWriter's TensorBoard scalars: every metric value, NaN included, reaches the event file,
and a NaN writes no warning to the console."""
import logging
import struct

import numpy as np


def read_scalars(directory):
    """{tag: [(step, value)]} of the event files in ``directory``: TFRecord frames (length, its CRC, the
    serialised Event, its CRC) read with tensorboardX's own protobuf."""
    from tensorboardX.proto import event_pb2

    scalars = {}
    for path in sorted(directory.iterdir()):
        data = path.read_bytes()
        at = 0
        while at < len(data):
            (length,) = struct.unpack("<Q", data[at:at + 8])
            event = event_pb2.Event.FromString(data[at + 12:at + 12 + length])
            at += 12 + length + 4
            for v in event.summary.value:
                scalars.setdefault(v.tag, []).append((event.step, v.simple_value))
    return scalars


def test_nan_metric_is_written_without_a_warning(tmp_path, caplog, capsys):
    from gedisc_jax.reporting.results import RunWriter

    writer = RunWriter(tmp_path, seeds=1, batch_size=16)
    with caplog.at_level(logging.WARNING):
        writer.write_chunk([0], np.array([[3.5]]),
                           {"train_return": np.array([[np.nan, 7.0]]), "q_loss": np.array([[1.5, np.inf]])})
        writer.close()
    assert not [r for r in caplog.records if "NaN or Inf" in r.getMessage()]
    captured = capsys.readouterr()
    assert "NaN or Inf" not in captured.out + captured.err
    scalars = read_scalars(tmp_path / "tb" / "seed_0")
    train_return = scalars["train/train_return"]
    assert train_return[0][0] == 16 and np.isnan(train_return[0][1]) and train_return[1] == (32, 7.0)
    assert scalars["train/q_loss"] == [(16, 1.5), (32, np.inf)]
    assert scalars["eval/return"] == [(0, 3.5)]
