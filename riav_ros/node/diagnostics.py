"""PipelineStats -> diagnostic_msgs/DiagnosticArray for /diagnostics (what rqt_robot_monitor shows).

Three statuses per report: ``<node>: inputs`` (rates, counts, ages; WARN when an input is stale or the
node reports an input problem such as pose publishers of the wrong type),
``<node>: inference`` (keyframes, predictions, latency, drops by reason, model and device; WARN when
something was dropped since the previous report) and ``<node>: outputs`` (depth rate and the age of the
last depth; WARN when depth is wanted and images arrive but no depth went out for the stale timeout).
The node adds ``<node>: adaptation`` (online adaptation's learner: steps, buffer, validation scores at the
start and now, swaps, last swap age, errors; WARN when a learner or save error happened since the previous
report).
Values are strings, as DiagnosticStatus requires; keys are stable so tests and dashboards can read them.
"""
from __future__ import annotations

import math
from typing import Any, Mapping, Sequence

from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

from riav_core.keyframes import KeyframeDecision
from riav_ros.pipeline.depth_pipeline import INPUT_NAMES, StatsSnapshot

__all__ = ["DiagnosticsBuilder", "values_of"]


def _fmt(value: float) -> str:
    return "nan" if isinstance(value, float) and math.isnan(value) else (
        f"{value:.3f}" if isinstance(value, float) else str(value))


def values_of(status: DiagnosticStatus) -> dict[str, str]:
    """A status' key/value list as a dict (for tests and tools)."""
    return {kv.key: kv.value for kv in status.values}


class DiagnosticsBuilder:
    """Builds one DiagnosticArray per call; remembers the previous drop counts to report new drops."""

    def __init__(self, node_name: str, hardware_id: str = "riav_depth_node") -> None:
        self.node_name = node_name
        self.hardware_id = hardware_id
        self._previous_drops: dict[str, int] = {}
        self._previous_adapt_errors = 0

    def build(self, stats: StatsSnapshot, *, stamp: Time, model_info: Mapping[str, str],
              stale_timeout: float, uptime_s: float, input_warnings: Sequence[str] = (),
              depth_wanted: bool = True, adaptation: Mapping[str, Any] | None = None) -> DiagnosticArray:
        """``input_warnings``: problems the node found with its inputs beyond what the counters show;
        ``depth_wanted``: a depth output is subscribed and enabled (otherwise no depth is expected);
        ``adaptation``: OnlineLearner.snapshot() ({}: adaptation never turned on; None: no adaptation status)."""
        array = DiagnosticArray()
        array.header.stamp = stamp
        array.status = [self._inputs(stats, stale_timeout, uptime_s, input_warnings),
                        self._inference(stats, model_info),
                        self._outputs(stats, stale_timeout, uptime_s, depth_wanted)]
        if adaptation is not None:
            array.status.append(self._adaptation(adaptation))
        return array

    def _adaptation(self, snapshot: Mapping[str, Any]) -> DiagnosticStatus:
        name = f"{self.node_name}: adaptation"
        if not snapshot:
            return DiagnosticStatus(level=DiagnosticStatus.OK, name=name, message="off (adapt false)",
                                    hardware_id=self.hardware_id, values=[KeyValue(key="state", value="off")])
        errors = int(snapshot["errors"]) + int(snapshot["save_errors"])
        new_errors, self._previous_adapt_errors = errors - self._previous_adapt_errors, errors
        age = snapshot["last_swap_age_s"]
        state = "paused" if snapshot["paused"] else "learning"
        values = [KeyValue(key="state", value=state),
                  KeyValue(key="steps", value=str(snapshot["steps"])),
                  KeyValue(key="buffer", value=str(snapshot["buffer"])),
                  KeyValue(key="held out", value=str(snapshot["holdout"])),
                  KeyValue(key="buffer bytes", value=str(snapshot["bytes"])),
                  KeyValue(key="keyframes added", value=str(snapshot["added"])),
                  KeyValue(key="evicted", value=str(snapshot["evicted"])),
                  KeyValue(key="rejected", value=str(snapshot["rejected"])),
                  KeyValue(key="validations", value=str(snapshot["validations"])),
                  KeyValue(key="validation start", value=_fmt(float(snapshot["validation_start"]))),
                  KeyValue(key="validation now", value=_fmt(float(snapshot["validation_now"]))),
                  KeyValue(key="swaps", value=str(snapshot["swaps"])),
                  KeyValue(key="weights version", value=str(snapshot["version"])),
                  KeyValue(key="last swap age (s)", value="never" if age is None else _fmt(float(age))),
                  KeyValue(key="errors", value=str(snapshot["errors"])),
                  KeyValue(key="save errors", value=str(snapshot["save_errors"])),
                  KeyValue(key="last error", value=str(snapshot["last_error"])),
                  KeyValue(key="yielded", value=str(snapshot["yielded"])),
                  KeyValue(key="resets", value=str(snapshot["resets"])),
                  KeyValue(key="resumed from", value=str(snapshot["resumed_from"]))]
        if new_errors > 0:
            level = DiagnosticStatus.WARN
            message = f"{new_errors} learner error(s) since the last report: {snapshot['last_error'] or 'save failed'}"
        else:
            level = DiagnosticStatus.OK
            message = f"{state}: {snapshot['steps']} steps, {snapshot['swaps']} swaps"
        return DiagnosticStatus(level=level, name=name, message=message, hardware_id=self.hardware_id, values=values)

    def _outputs(self, stats: StatsSnapshot, stale_timeout: float, uptime_s: float,
                 depth_wanted: bool) -> DiagnosticStatus:
        age = stats.depth_age_s
        images_flow = stats.input_ages_s["image"] <= stale_timeout
        # like a stale input: no depth yet counts only once the node has been up for the timeout
        late = age > stale_timeout and (math.isfinite(age) or uptime_s > stale_timeout)
        values = [KeyValue(key="depth rate (Hz)", value=_fmt(stats.depth_rate_hz)),
                  KeyValue(key="depth published", value=str(stats.depth_published)),
                  KeyValue(key="depth age (s)", value="never" if math.isinf(age) else _fmt(age)),
                  KeyValue(key="depth wanted", value=str(depth_wanted).lower())]
        if depth_wanted and images_flow and late:
            level = DiagnosticStatus.WARN
            message = (f"no depth for more than {stale_timeout:g} s while images arrive (only keyframes are "
                       f"predicted: is the camera moving? see the inference status for drops)")
        elif not depth_wanted:
            level, message = DiagnosticStatus.OK, "no depth subscriber"
        elif math.isinf(age):
            level, message = DiagnosticStatus.OK, "no depth yet"
        else:
            level, message = DiagnosticStatus.OK, f"depth at {stats.depth_rate_hz:.2f} Hz, last {age:.2f} s ago"
        return DiagnosticStatus(level=level, name=f"{self.node_name}: outputs", message=message,
                                hardware_id=self.hardware_id, values=values)

    def _inputs(self, stats: StatsSnapshot, stale_timeout: float, uptime_s: float,
                input_warnings: Sequence[str]) -> DiagnosticStatus:
        values, stale = [], []
        for name in INPUT_NAMES:
            age = stats.input_ages_s[name]
            # Never received counts as stale only once the node has been up for the timeout.
            if age > stale_timeout and (math.isfinite(age) or uptime_s > stale_timeout):
                stale.append(name)
            values += [KeyValue(key=f"{name} rate (Hz)", value=_fmt(stats.input_rates_hz[name])),
                       KeyValue(key=f"{name} received", value=str(stats.input_counts[name])),
                       KeyValue(key=f"{name} age (s)", value="never" if math.isinf(age) else _fmt(age))]
        problems = list(input_warnings)
        if stale:
            problems.append(f"stale input: no {', '.join(stale)} for more than {stale_timeout:g} s")
        if problems:
            level, message = DiagnosticStatus.WARN, "; ".join(problems)
        else:
            level, message = DiagnosticStatus.OK, "receiving image, camera_info and pose"
        values.append(KeyValue(key="stale inputs", value=",".join(stale)))
        values.append(KeyValue(key="input warnings", value="; ".join(input_warnings)))
        return DiagnosticStatus(level=level, name=f"{self.node_name}: inputs", message=message,
                                hardware_id=self.hardware_id, values=values)

    def _inference(self, stats: StatsSnapshot, model_info: Mapping[str, str]) -> DiagnosticStatus:
        new_drops = {reason: count - self._previous_drops.get(reason, 0) for reason, count in stats.drops.items()
                     if count > self._previous_drops.get(reason, 0)}
        self._previous_drops = dict(stats.drops)
        keyframes = sum(stats.decisions.get(decision.name, 0) for decision in KeyframeDecision if decision.stored)
        e2e_median, e2e_p95 = stats.end_to_end_ms
        model_median, model_p95 = stats.model_ms
        values = [KeyValue(key=key, value=str(value)) for key, value in model_info.items()]
        values += [
            KeyValue(key="synced frames", value=str(stats.synced_frames)),
            KeyValue(key="keyframes", value=str(keyframes)),
            KeyValue(key="predictions", value=str(stats.predictions)),
            KeyValue(key="skipped (no subscribers)", value=str(stats.skipped_no_subscribers)),
            KeyValue(key="buffer resets", value=str(stats.resets)),
            KeyValue(key="end-to-end latency median (ms)", value=_fmt(e2e_median)),
            KeyValue(key="end-to-end latency p95 (ms)", value=_fmt(e2e_p95)),
            KeyValue(key="model latency median (ms)", value=_fmt(model_median)),
            KeyValue(key="model latency p95 (ms)", value=_fmt(model_p95)),
        ]
        values += [KeyValue(key=f"decision {name}", value=str(n)) for name, n in sorted(stats.decisions.items())]
        values += [KeyValue(key=f"published {key}", value=str(n)) for key, n in sorted(stats.outputs.items())]
        values += [KeyValue(key=f"drops {reason}", value=str(n)) for reason, n in sorted(stats.drops.items())]
        values.append(KeyValue(key="drops total", value=str(sum(stats.drops.values()))))
        values += [KeyValue(key=f"last prediction {key}", value=_fmt(value))
                   for key, value in sorted(stats.last_prediction.items())]
        if new_drops:
            level = DiagnosticStatus.WARN
            message = "dropped since last report: " + ", ".join(f"{r}={n}" for r, n in sorted(new_drops.items()))
        else:
            level = DiagnosticStatus.OK
            message = (f"{stats.predictions} predictions, end-to-end median {_fmt(e2e_median)} ms"
                       if stats.predictions else "no prediction yet")
        return DiagnosticStatus(level=level, name=f"{self.node_name}: inference", message=message,
                                hardware_id=self.hardware_id, values=values)
