"""Gemm tables: the file format and its checks, the winner recorder and the table-lookup Inductor choices."""

from __future__ import annotations

import json
import math
import os

import numpy as np
import pytest
import sympy
import torch

from yoeo_policies import gemm_table
from yoeo_policies.algorithm import YOEOLearner
from yoeo_policies.config import YOEOConfig
from yoeo_policies.gemm_table import GemmTableError

SHIPPED_TABLES = sorted(gemm_table.TABLE_DIR.glob("*.json"))


def sample_entries() -> dict:
    return {
        "mm:[[256,64],[64,256]]": [{"template_id": "triton::mm", "BLOCK_M": 64, "BLOCK_N": 128, "num_warps": 4,
                                    "template_hash": "abc123"}],
        "addmm:[[256,11],[11,256]]": [{"template_id": "aten::addmm"}],
    }


def document_for(entries: dict, capability: str = "sm90") -> dict:
    return {"format": gemm_table.TABLE_FORMAT, "capability": capability, "entries": entries,
            "entries_sha256": gemm_table.entries_sha256(entries)}


# ------------------------------------------------------------------ files


def test_write_then_read_round_trips_the_entries(tmp_path):
    document = document_for(sample_entries())
    path = tmp_path / "tables" / "sm90.json"
    assert gemm_table.write_table(document, path) == path
    read = gemm_table.read_table(path)
    assert read["entries"] == sample_entries()
    assert read["capability"] == "sm90"
    assert read["entries_sha256"] == gemm_table.entries_sha256(sample_entries())
    # atomic: only the table is left, no temporary file beside it
    assert [p.name for p in path.parent.iterdir()] == ["sm90.json"]


def test_write_table_replaces_a_table_atomically(tmp_path, monkeypatch):
    path = tmp_path / "sm90.json"
    gemm_table.write_table(document_for(sample_entries()), path)
    newer = {"mm:key": [{"template_id": "aten::mm"}]}
    gemm_table.write_table(document_for(newer), path)
    assert gemm_table.read_table(path)["entries"] == newer
    assert [p.name for p in tmp_path.iterdir()] == ["sm90.json"]

    def interrupted(src, dst):
        raise OSError("interrupted")

    monkeypatch.setattr(os, "replace", interrupted)
    with pytest.raises(OSError, match="interrupted"):
        gemm_table.write_table(document_for(sample_entries()), path)
    assert gemm_table.read_table(path)["entries"] == newer  # the old table stays whole
    assert [p.name for p in tmp_path.iterdir()] == ["sm90.json"]


def test_write_table_refuses_an_invalid_document_and_writes_nothing(tmp_path):
    document = document_for(sample_entries())
    document["entries_sha256"] = "0" * 64
    with pytest.raises(GemmTableError, match="entries_sha256"):
        gemm_table.write_table(document, tmp_path / "sm90.json")
    assert list(tmp_path.iterdir()) == []


def test_checksum_is_independent_of_key_order():
    entries = sample_entries()
    reordered = dict(reversed(list(entries.items())))
    assert gemm_table.entries_sha256(reordered) == gemm_table.entries_sha256(entries)
    changed = sample_entries()
    changed["mm:[[256,64],[64,256]]"][0]["BLOCK_M"] = 32
    assert gemm_table.entries_sha256(changed) != gemm_table.entries_sha256(entries)


def test_read_table_refuses_a_missing_file(tmp_path):
    with pytest.raises(GemmTableError, match="does not exist"):
        gemm_table.read_table(tmp_path / "sm90.json")


def test_read_table_refuses_invalid_json(tmp_path):
    path = tmp_path / "sm90.json"
    path.write_text('{"format": "yoeo-gemm-table/1", "entries": {', encoding="utf-8")
    with pytest.raises(GemmTableError, match="not valid JSON"):
        gemm_table.read_table(path)


def test_read_table_refuses_a_document_that_is_not_an_object(tmp_path):
    path = tmp_path / "sm90.json"
    path.write_text("[]", encoding="utf-8")
    with pytest.raises(GemmTableError, match="expected a JSON object"):
        gemm_table.read_table(path)


def test_read_table_refuses_an_edited_entry_and_names_the_file(tmp_path):
    path = tmp_path / "sm90.json"
    gemm_table.write_table(document_for(sample_entries()), path)
    document = json.loads(path.read_text(encoding="utf-8"))
    document["entries"]["mm:[[256,64],[64,256]]"][0]["BLOCK_M"] = 32
    path.write_text(json.dumps(document), encoding="utf-8")
    with pytest.raises(GemmTableError, match="entries_sha256 does not match") as error:
        gemm_table.read_table(path)
    assert str(path) in str(error.value)


@pytest.mark.parametrize("mutate, match", [
    (lambda d: d.update(format="yoeo-gemm-table/0"), r"format is 'yoeo-gemm-table/0', expected 'yoeo-gemm-table/1'"),
    (lambda d: d.pop("format"), "format is None"),
    (lambda d: d.update(entries=[["mm", [{"template_id": "mm"}]]]), "'entries' must be an object"),
    (lambda d: d.update(entries={"mm:key": []}), "entry 'mm:key' must be a non-empty list"),
    (lambda d: d.update(entries={"mm:key": {"template_id": "mm"}}), "entry 'mm:key' must be a non-empty list"),
    (lambda d: d.update(entries={"mm:key": [{"BLOCK_M": 64}]}), "entry 'mm:key' has a config without a string"),
    (lambda d: d.update(entries={"mm:key": [{"template_id": 3}]}), "config without a string 'template_id'"),
    (lambda d: d.update(entries={"mm:key": ["triton::mm"]}), "config without a string 'template_id'"),
    (lambda d: d.pop("entries_sha256"), "entries_sha256 does not match"),
])
def test_validate_table_names_the_problem(mutate, match):
    document = document_for({"mm:key": [{"template_id": "triton::mm", "BLOCK_M": 64}]})
    assert gemm_table.validate_table(document) == {"mm:key": [{"template_id": "triton::mm", "BLOCK_M": 64}]}
    mutate(document)
    with pytest.raises(GemmTableError, match=match) as error:
        gemm_table.validate_table(document, "sm90.json")
    assert str(error.value).startswith("sm90.json: ")


def test_validate_table_refuses_a_checksum_of_other_entries():
    document = document_for(sample_entries())
    document["entries"] = {"mm:key": [{"template_id": "triton::mm"}]}
    with pytest.raises(GemmTableError, match="entries_sha256"):
        gemm_table.validate_table(document)


def test_gemm_table_error_is_a_value_error():
    assert issubclass(GemmTableError, ValueError)


# ------------------------------------------------------------------ kernel parameters


def test_json_params_keeps_json_values_and_converts_numbers():
    kept = gemm_table.json_params({
        "BLOCK_M": np.int64(64), "BLOCK_K": sympy.Integer(32), "num_stages": 3, "GROUP_M": True,
        "ALLOW_TF32": False, "scale": np.float32(0.5), "ratio": 1.25, "layout": "row", "EVEN_K": None,
    })
    assert kept == {"BLOCK_M": 64, "BLOCK_K": 32, "num_stages": 3, "GROUP_M": True, "ALLOW_TF32": False,
                    "scale": 0.5, "ratio": 1.25, "layout": "row", "EVEN_K": None}
    assert type(kept["BLOCK_M"]) is int and type(kept["BLOCK_K"]) is int
    assert type(kept["scale"]) is float
    assert kept["GROUP_M"] is True and kept["ALLOW_TF32"] is False  # bools stay bools, not 1/0
    json.dumps(kept, allow_nan=False)


def test_json_params_drops_non_json_values():
    def epilogue(x):
        return x

    kept = gemm_table.json_params({
        "ACC_TYPE": torch.float32, "epilogue_fn": epilogue, "prefix": [1, 2], "shape": (64, 64),
        "nan": math.nan, "inf": math.inf, "neg_inf": -np.float64("inf"), "BLOCK_N": 128,
    })
    assert kept == {"BLOCK_N": 128}


# ------------------------------------------------------------------ recording


class FakeTemplate:
    def __init__(self, uid: str, src_hash=None):
        self.uid = uid
        self.src_hash = src_hash


class FakeParams:
    def __init__(self, **kwargs):
        self.kwargs = kwargs

    def to_kwargs(self) -> dict:
        return dict(self.kwargs)


class FakeKTC:
    def __init__(self, template: FakeTemplate, **params):
        self.template = template
        self.params = FakeParams(**params)


class FakeChoice:
    def __init__(self, uid: str, key: str | None = "mm:key", src_hash=None, **params):
        self.annotations = {"ktc": FakeKTC(FakeTemplate(uid, src_hash), **params)}
        if key is not None:
            self.annotations[gemm_table._KEY_ANNOTATION] = key


def test_record_winner_enters_the_fastest_finite_choice():
    entries: dict = {}
    best: dict = {}
    slow = FakeChoice("aten::mm")
    fast = FakeChoice("triton::mm", BLOCK_M=64, BLOCK_N=np.int32(32), ACC_TYPE=torch.float32)
    broken = FakeChoice("triton::tma_mm", BLOCK_M=128)
    gemm_table.record_winner(entries, best, {slow: 0.030, broken: math.inf, fast: 0.010})
    assert entries == {"mm:key": [{"template_id": "triton::mm", "BLOCK_M": 64, "BLOCK_N": 32}]}
    assert best == {"mm:key": 0.010}


def test_record_winner_ignores_inf_timings():
    entries: dict = {}
    best: dict = {}
    failed = FakeChoice("triton::mm", BLOCK_M=16)
    negative = FakeChoice("triton::mm", BLOCK_M=32)
    undefined = FakeChoice("triton::mm", BLOCK_M=128)
    blas = FakeChoice("aten::mm")
    gemm_table.record_winner(entries, best, {failed: math.inf, undefined: math.nan, negative: -math.inf, blas: 0.5})
    assert entries == {"mm:key": [{"template_id": "aten::mm"}]}
    assert best == {"mm:key": 0.5}


def test_record_winner_records_nothing_when_every_timing_is_inf():
    entries: dict = {}
    best: dict = {}
    gemm_table.record_winner(entries, best, {FakeChoice("triton::mm"): math.inf, FakeChoice("aten::mm"): math.inf})
    gemm_table.record_winner(entries, best, {})
    assert entries == {} and best == {}


def test_record_winner_records_nothing_for_a_choice_without_annotations():
    class Bare:
        pass

    class Unannotated:
        annotations: dict = {}

    entries: dict = {}
    best: dict = {}
    gemm_table.record_winner(entries, best, {Bare(): 0.1})
    gemm_table.record_winner(entries, best, {Unannotated(): 0.1})
    gemm_table.record_winner(entries, best, {FakeChoice("triton::mm", key=None): 0.1})  # no lookup key
    no_ktc = FakeChoice("triton::mm")
    del no_ktc.annotations["ktc"]
    gemm_table.record_winner(entries, best, {no_ktc: 0.1})
    assert entries == {} and best == {}


def test_record_winner_keeps_the_faster_winner_of_a_key_autotuned_twice():
    entries: dict = {}
    best: dict = {}
    gemm_table.record_winner(entries, best, {FakeChoice("triton::mm", BLOCK_M=64): 0.020,
                                             FakeChoice("aten::mm"): 0.030})
    assert entries["mm:key"] == [{"template_id": "triton::mm", "BLOCK_M": 64}]
    # a slower later winner does not replace it, nor does an equally fast one
    gemm_table.record_winner(entries, best, {FakeChoice("triton::mm", BLOCK_M=32): 0.025})
    gemm_table.record_winner(entries, best, {FakeChoice("aten::mm"): 0.020})
    assert entries["mm:key"] == [{"template_id": "triton::mm", "BLOCK_M": 64}]
    assert best["mm:key"] == 0.020
    # a faster later winner does
    gemm_table.record_winner(entries, best, {FakeChoice("triton::mm", BLOCK_M=128): 0.015})
    assert entries["mm:key"] == [{"template_id": "triton::mm", "BLOCK_M": 128}]
    assert best["mm:key"] == 0.015
    # another key is entered beside it
    gemm_table.record_winner(entries, best, {FakeChoice("aten::mm", key="addmm:key"): 0.040})
    assert entries == {"mm:key": [{"template_id": "triton::mm", "BLOCK_M": 128}],
                       "addmm:key": [{"template_id": "aten::mm"}]}


def test_record_winner_stores_the_template_hash_when_it_is_a_string():
    entries: dict = {}
    best: dict = {}
    gemm_table.record_winner(entries, best, {FakeChoice("triton::mm", src_hash="f00d", BLOCK_M=64): 0.1})
    assert entries["mm:key"] == [{"template_id": "triton::mm", "BLOCK_M": 64, "template_hash": "f00d"}]
    gemm_table.record_winner(entries, best, {FakeChoice("aten::mm", key="k2", src_hash=None): 0.1})
    gemm_table.record_winner(entries, best, {FakeChoice("aten::mm", key="k3", src_hash=1234): 0.1})
    assert entries["k2"] == [{"template_id": "aten::mm"}]
    assert entries["k3"] == [{"template_id": "aten::mm"}]


def test_recorded_entries_form_a_valid_table(tmp_path):
    entries: dict = {}
    best: dict = {}
    gemm_table.record_winner(entries, best, {FakeChoice("triton::mm", src_hash="f00d", BLOCK_M=np.int64(64),
                                                        scale=np.float64(2.0), ACC_TYPE=torch.float32): 0.1})
    gemm_table.record_winner(entries, best, {FakeChoice("aten::mm", key="k2"): 0.2})
    path = gemm_table.write_table(document_for(entries), tmp_path / "sm90.json")
    assert gemm_table.read_table(path)["entries"] == entries


def test_recording_choices_installs_the_recorder_and_feeds_winners():
    from torch._inductor import config as inductor_config
    from torch._inductor import select_algorithm
    from torch._inductor.virtualized import V

    recording_class, _ = gemm_table._choices_classes()
    previous, caches_disabled = V.choices, inductor_config.force_disable_caches
    with gemm_table.recording_choices() as entries:
        assert isinstance(V.choices, recording_class)
        assert inductor_config.force_disable_caches
        feedback = select_algorithm.get_algorithm_selector_cache().feedback_saver_fns
        assert len(feedback) == 1
        feedback[0]({FakeChoice("triton::mm", BLOCK_M=64): 0.1}, "mm", [], [], None, {})
        assert entries == {"mm:key": [{"template_id": "triton::mm", "BLOCK_M": 64}]}
    assert V.choices is previous
    assert not select_algorithm.get_algorithm_selector_cache().feedback_saver_fns
    assert inductor_config.force_disable_caches == caches_disabled


def test_recording_choices_tags_each_choice_with_its_lookup_key(monkeypatch):
    recording_class, _ = gemm_table._choices_classes()
    recording = recording_class()
    monkeypatch.setattr(recording, "make_lookup_key",
                        lambda kernel_inputs, op_name, include_device=False: f"{op_name}:key")
    first, second = FakeChoice("aten::mm", key=None), FakeChoice("triton::mm", key=None)
    choices = recording._finalize_template_configs({"a": iter([first]), "b": iter([second])}, object(), [], "mm")
    assert choices == [first, second]
    assert first.annotations[gemm_table._KEY_ANNOTATION] == "mm:key"
    assert second.annotations[gemm_table._KEY_ANNOTATION] == "mm:key"


def test_record_table_refuses_a_cpu_device():
    with pytest.raises(ValueError, match="CUDA"):
        gemm_table.record_table(lambda: None, torch.device("cpu"))


# ------------------------------------------------------------------ table lookup choices


KEY = "bmm:fixed-key"


class FakeTritonTemplate:
    uid = "triton::fake_bmm"
    src_hash = "feedbeef"


@pytest.fixture
def lookup():
    """A TableChoices whose table and key are given by the test (its CUDA-only parts bypassed)."""
    from torch._inductor.kernel.bmm import aten_bmm

    _, table_choices = gemm_table._choices_classes()

    class FixedTableChoices(table_choices):
        def __init__(self, table, key=KEY):
            super().__init__()
            self.table, self.key, self.created = table, key, []

        def _get_lookup_table(self):
            return self.table

        def make_lookup_key(self, kernel_inputs, op_name, include_device=False):
            return self.key

        def _create_lookup_choices(self, lookup_results, templates, kernel_inputs, op_name):
            self.created.append(lookup_results)
            return ["looked-up"]

    fake = FakeTritonTemplate()
    a1, t1, t2 = object(), object(), object()

    def finalize(choices):
        template_choices = {aten_bmm.uid: iter([a1]), fake.uid: iter([t1, t2])}
        return choices._finalize_template_configs(template_choices, object(), [aten_bmm, fake], "bmm")

    return FixedTableChoices, finalize, (a1, t1, t2), aten_bmm, fake


def test_table_choices_keeps_only_the_blas_kernels_for_a_matmul_not_in_the_table(lookup):
    choices_class, finalize, (a1, t1, t2), _, fake = lookup
    choices = choices_class({"mm:other-key": [{"template_id": fake.uid, "BLOCK_M": 64}]})
    assert finalize(choices) == [a1]
    assert choices.created == []


def test_table_choices_with_an_empty_table_behaves_as_inductors_default(lookup):
    from torch._inductor.choices import InductorChoices

    choices_class, finalize, (a1, t1, t2), aten_bmm, fake = lookup
    assert finalize(choices_class({})) == [a1, t1, t2]
    default = InductorChoices()._finalize_template_configs(
        {aten_bmm.uid: iter([a1]), fake.uid: iter([t1, t2])}, object(), [aten_bmm, fake], "bmm")
    assert default == [a1, t1, t2]


def test_table_choices_without_a_lookup_key_behaves_as_inductors_default(lookup):
    """A device Inductor's lookup table does not serve (the CPU) has no key: every candidate stays."""
    choices_class, finalize, (a1, t1, t2), _, fake = lookup
    choices = choices_class({KEY: [{"template_id": fake.uid, "BLOCK_M": 64}]}, key=None)
    assert finalize(choices) == [a1, t1, t2]
    assert choices.created == []


def test_table_choices_takes_the_recorded_kernel_of_a_matmul_in_the_table(lookup):
    choices_class, finalize, _, _, fake = lookup
    choices = choices_class({KEY: [{"template_id": fake.uid, "template_hash": fake.src_hash, "BLOCK_M": 64}]})
    assert finalize(choices) == ["looked-up"]
    assert choices.created == [{fake.uid: [{"BLOCK_M": 64}]}]
    blas = choices_class({KEY: [{"template_id": "aten::bmm"}]})
    assert finalize(blas) == ["looked-up"]
    assert blas.created == [{"aten::bmm": [{}]}]


def test_table_choices_keeps_the_blas_kernels_when_the_recorded_template_is_unusable(lookup):
    choices_class, finalize, (a1, _, _), _, fake = lookup
    unknown = choices_class({KEY: [{"template_id": "triton::no_such_template", "BLOCK_M": 64}]})
    assert finalize(unknown) == [a1]
    changed = choices_class({KEY: [{"template_id": fake.uid, "template_hash": "stale", "BLOCK_M": 64}]})
    assert finalize(changed) == [a1]
    assert unknown.created == [] and changed.created == []


class Tagged:
    """A candidate the recorder can annotate."""

    def __init__(self) -> None:
        self.annotations: dict = {}


def test_recording_autotunes_only_what_its_table_does_not_hold(monkeypatch):
    """A recording continued from a table cut short takes the recorded kernel where it has one (one candidate, no
    benchmark) and offers every candidate elsewhere, each tagged with its key so that its winner is recorded."""
    from torch._inductor.kernel.bmm import aten_bmm

    recording_class, _ = gemm_table._choices_classes()
    fake = FakeTritonTemplate()
    recorded = Tagged()
    recording = recording_class({KEY: [{"template_id": fake.uid, "BLOCK_M": 64}]})
    monkeypatch.setattr(recording, "_create_lookup_choices", lambda results, *args: [recorded])
    for key, expected in ((KEY, "recorded"), ("bmm:new-key", "all")):
        monkeypatch.setattr(recording, "make_lookup_key", lambda kernel_inputs, op_name, include_device=False,
                            key=key: key)
        a1, t1, t2 = Tagged(), Tagged(), Tagged()
        choices = recording._finalize_template_configs({aten_bmm.uid: iter([a1]), fake.uid: iter([t1, t2])},
                                                       object(), [aten_bmm, fake], "bmm")
        assert choices == ([recorded] if expected == "recorded" else [a1, t1, t2])
        assert all(choice.annotations[gemm_table._KEY_ANNOTATION] == key for choice in choices)


def test_recording_continues_a_table_and_reports_each_new_entry():
    earlier = {"mm:old": [{"template_id": "aten::mm"}]}
    saved: list[dict] = []
    with gemm_table.recording_choices(earlier, on_entry=lambda entries: saved.append(dict(entries))) as entries:
        assert entries is earlier
        from torch._inductor import select_algorithm

        feedback = select_algorithm.get_algorithm_selector_cache().feedback_saver_fns[-1]
        feedback({FakeChoice("triton::mm", BLOCK_M=64): 0.1}, "mm", [], [], None, {})
        feedback({FakeChoice("triton::mm", BLOCK_M=32): 0.2}, "mm", [], [], None, {})  # slower: not entered
    assert saved == [{"mm:old": [{"template_id": "aten::mm"}],
                      "mm:key": [{"template_id": "triton::mm", "BLOCK_M": 64}]}]


def test_choices_classes_are_inductor_choices():
    from torch._inductor.choices import InductorChoices
    from torch._inductor.lookup_table import LookupTableChoices

    recording_class, table_class = gemm_table._choices_classes()
    assert gemm_table._choices_classes() == (recording_class, table_class)
    assert issubclass(recording_class, LookupTableChoices) and issubclass(recording_class, InductorChoices)
    assert issubclass(table_class, LookupTableChoices)
    uuids = {recording_class().uuid(), table_class().uuid()}
    assert len(uuids) == 2 and all(isinstance(uuid, str) and uuid for uuid in uuids)


def test_install_table_choices_installs_one_handler():
    from torch._inductor.choices import InductorChoices
    from torch._inductor.virtualized import V

    _, table_class = gemm_table._choices_classes()
    previous = V.choices
    try:
        V.set_choices_handler(InductorChoices())
        gemm_table.install_table_choices()
        installed = V.choices
        assert isinstance(installed, table_class)
        gemm_table.install_table_choices()
        assert V.choices is installed
    finally:
        V.set_choices_handler(previous)
    assert V.choices is previous


def test_table_compile_options_pass_the_entries_to_inductor():
    from torch._inductor import config as inductor_config

    options = gemm_table.table_compile_options(sample_entries())
    assert options == {"max_autotune_gemm": True, "lookup_table.table": sample_entries()}
    with inductor_config.patch(options):  # names real Inductor options
        assert inductor_config.lookup_table.table == sample_entries()


# ------------------------------------------------------------------ the learner and the shipped tables


def test_compile_losses_with_the_table_on_the_cpu_uses_no_table():
    learner = YOEOLearner(3, 2, YOEOConfig())
    learner.gemm_table = "stale.json"
    learner.compile_losses(autotune="table")
    assert learner.gemm_table is None
    assert gemm_table.find_table(torch.device("cpu")) is None


def test_compile_losses_refuses_an_unknown_autotune_value():
    learner = YOEOLearner(3, 2, YOEOConfig())
    with pytest.raises(ValueError, match="'off', 'table', 'gemm' or 'full'"):
        learner.compile_losses(autotune="tabel")


@pytest.mark.parametrize("path", SHIPPED_TABLES or [None], ids=[path.name for path in SHIPPED_TABLES] or ["none"])
def test_shipped_table_is_valid_and_named_for_its_capability(path):
    if path is None:
        pytest.skip(f"no gemm table is shipped yet: {gemm_table.TABLE_DIR} has no JSON file")
    document = gemm_table.read_table(path)
    assert document["format"] == gemm_table.TABLE_FORMAT
    assert document["capability"] == path.stem
    assert document["entries"]
    assert document["complete"] is True, f"{path.name} is a recording cut short: finish it before shipping it"


def test_compiled_losses_lower_their_backward_with_the_forward():
    """The gemm table's choices handler is per thread; a backward lowered lazily (in autograd's device thread on
    CUDA) would miss it. Here the matmuls of the backward are lowered at the first forward call already."""
    from torch._inductor.choices import InductorChoices
    from torch._inductor.virtualized import V

    from yoeo_policies.algorithm import _compile_with_backward

    class CountingChoices(InductorChoices):
        calls = 0

        def _finalize_template_configs(self, *args, **kwargs):
            CountingChoices.calls += 1
            return super()._finalize_template_configs(*args, **kwargs)

    torch._dynamo.reset()
    weight = torch.randn(7, 5, requires_grad=True)
    loss = _compile_with_backward(lambda x: torch.tanh(x @ weight).sum(), {})
    from torch._inductor import config as inductor_config

    previous = V.choices
    try:
        V.set_choices_handler(CountingChoices())
        with inductor_config.patch(force_disable_caches=True):  # lowered here, not read from Inductor's cache
            value = loss(torch.randn(6, 7))
        after_forward = CountingChoices.calls
        value.backward()
    finally:
        V.set_choices_handler(previous)
    assert after_forward >= 2  # the forward matmul and the backward's weight gradient
    assert CountingChoices.calls == after_forward  # nothing was lowered during backward()
    assert weight.grad is not None and weight.grad.shape == weight.shape


def test_tables_are_looked_for_in_the_user_directories_first(tmp_path, monkeypatch):
    first, second = tmp_path / "a", tmp_path / "b"
    monkeypatch.setenv(gemm_table.TABLE_DIR_ENV, os.pathsep.join([str(first), "", str(second)]))
    assert gemm_table.table_dirs() == [first, second, gemm_table.TABLE_DIR]
    monkeypatch.delenv(gemm_table.TABLE_DIR_ENV)
    assert gemm_table.table_dirs() == [gemm_table.TABLE_DIR]


def test_find_table_takes_the_first_directory_holding_the_capability(tmp_path, monkeypatch):
    first, second = tmp_path / "a", tmp_path / "b"
    for directory in (first, second):
        gemm_table.write_table(document_for(sample_entries()), directory / "sm90.json")
    monkeypatch.setenv(gemm_table.TABLE_DIR_ENV, os.pathsep.join([str(tmp_path / "none"), str(second), str(first)]))
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(gemm_table, "capability_name", lambda device=None: "sm90")
    assert gemm_table.find_table(torch.device("cuda")) == second / "sm90.json"
    monkeypatch.setattr(gemm_table, "capability_name", lambda device=None: "sm80")
    assert gemm_table.find_table(torch.device("cuda")) is None
    assert gemm_table.find_table(torch.device("cpu")) is None


def test_a_table_reaches_inductors_lowering_of_forward_and_backward_matmuls(monkeypatch):
    """Through Inductor itself, on the CPU: Inductor's lookup table serves CUDA devices only, so the device key is
    faked and the BLAS kernel is what the table records; its matmuls, the backward's weight gradient included, then
    take the table's kernel (one looked-up choice each) and the loss and gradient are unchanged."""
    from torch._inductor import config as inductor_config
    from torch._inductor.lookup_table import LookupTableChoices
    from torch._inductor.virtualized import V

    from yoeo_policies.algorithm import _compile_with_backward

    monkeypatch.setattr(LookupTableChoices, "_get_device_key", staticmethod(lambda device: "cpu-test"))
    _, table_class = gemm_table._choices_classes()

    class Probe(table_class):
        keys: list = []
        looked_up: list = []

        def _get_lookup_table(self):  # the inherited one answers {} without CUDA
            return inductor_config.lookup_table.table or {}

        def make_lookup_key(self, kernel_inputs, op_name, include_device=False):
            key = super().make_lookup_key(kernel_inputs, op_name, include_device)
            Probe.keys.append(key)
            return key

        def _create_lookup_choices(self, *args):
            choices = super()._create_lookup_choices(*args)
            Probe.looked_up.append(len(choices))
            return choices

    torch.manual_seed(0)
    weight, x = torch.randn(7, 5, requires_grad=True), torch.randn(6, 7)
    expected = torch.tanh(x @ weight).sum()
    (expected_grad,) = torch.autograd.grad(expected, weight)
    previous = V.choices
    try:
        V.set_choices_handler(Probe())
        results = []
        for table in ({"unrelated-key": [{"template_id": "aten::mm"}]}, None):
            if table is None:  # the second compilation: every matmul key the first one met, with the BLAS kernel
                table = {key: [{"template_id": "aten::mm"}] for key in Probe.keys}
            Probe.looked_up.clear()
            torch._dynamo.reset()
            weight.grad = None
            loss = _compile_with_backward(lambda inputs: torch.tanh(inputs @ weight).sum(),
                                          gemm_table.table_compile_options(table))
            with inductor_config.patch(force_disable_caches=True, max_autotune_gemm_backends="ATEN"):
                value = loss(x)
                value.backward()
            results.append((list(Probe.looked_up), float(value), weight.grad.clone()))
    finally:
        V.set_choices_handler(previous)
    (missed, first_value, first_grad), (hits, second_value, second_grad) = results
    assert missed == []  # no key of the first table matched
    assert hits == [1, 1]  # the forward matmul and the weight gradient, one choice each
    for value, grad in ((first_value, first_grad), (second_value, second_grad)):
        assert value == pytest.approx(float(expected), rel=1e-5)
        torch.testing.assert_close(grad, expected_grad)


# ------------------------------------------------------------------ recording the training step, and the CLI


def test_shape_dataset_has_the_sizes_and_valid_episode_ends():
    from yoeo_policies.gemm_recording import shape_dataset

    dataset = shape_dataset(11, 3, transitions=2_500, seed=1)
    assert (dataset.obs_dim, dataset.act_dim) == (11, 3)
    assert sum(len(episode.actions) for episode in dataset.episodes) == 2_500
    for episode in dataset.episodes:
        ends = episode.terminations | episode.truncations
        assert ends[-1] and not ends[:-1].any() and not (episode.terminations & episode.truncations).any()
    with pytest.raises(ValueError, match="obs_dim, act_dim and transitions must be >= 1"):
        shape_dataset(0, 3)


def test_recording_refuses_a_cpu_device(capsys):
    from yoeo_policies.cli import main

    assert main(["gemm-table", "record", "--device", "cpu"]) == 2
    assert "recorded on a CUDA device" in capsys.readouterr().err


def test_gemm_table_show_summarises_a_table_file(tmp_path, capsys):
    from yoeo_policies.cli import main

    entries = sample_entries()
    document = {**document_for(entries), "device_name": "NVIDIA H200", "torch": "2.11.0", "complete": False}
    path = gemm_table.write_table(document, tmp_path / "sm90.json")
    assert main(["gemm-table", "show", str(path)]) == 0
    out = capsys.readouterr().out
    assert "sm90 table from NVIDIA H200, torch 2.11.0" in out and "2 matmuls" in out and "incomplete" in out
    assert "| triton::mm | 1 |" in out and "| aten::addmm | 1 |" in out
    (tmp_path / "bad.json").write_text("{}")
    assert main(["gemm-table", "show", str(tmp_path / "bad.json")]) == 2
    assert "format" in capsys.readouterr().err


def test_gemm_table_show_says_which_table_this_gpu_uses(tmp_path, monkeypatch, capsys):
    from yoeo_policies.cli import main

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert main(["gemm-table", "show"]) == 0
    assert "no CUDA device here" in capsys.readouterr().out
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(gemm_table, "capability_name", lambda device=None: "sm80")
    monkeypatch.setattr(gemm_table, "find_table", lambda device: None)
    assert main(["gemm-table", "show"]) == 0
    assert "no gemm table for sm80" in capsys.readouterr().out
    path = gemm_table.write_table(document_for(sample_entries(), "sm80"), tmp_path / "sm80.json")
    monkeypatch.setattr(gemm_table, "find_table", lambda device: path)
    monkeypatch.setattr(torch.cuda, "get_device_name", lambda device=None: "NVIDIA A100")
    assert main(["gemm-table", "show"]) == 0
    out = capsys.readouterr().out
    assert f"this GPU (NVIDIA A100) uses {path}" in out and "2 matmuls" in out


def test_a_torch_without_inductor_lookup_tables_compiles_as_off(tmp_path, monkeypatch):
    this_torch = gemm_table.lookup_supported
    table = gemm_table.write_table(document_for(sample_entries()), tmp_path / "sm90.json")
    monkeypatch.setattr(gemm_table, "find_table", lambda device: table)
    learner = YOEOLearner(3, 2, YOEOConfig())
    monkeypatch.setattr(gemm_table, "lookup_supported", lambda: False)
    learner.compile_losses(autotune="table")
    assert learner.gemm_table is None
    monkeypatch.setattr(gemm_table, "lookup_supported", lambda: True)
    from torch._inductor.virtualized import V

    previous = V.choices
    try:
        learner.compile_losses(autotune="table")  # installs the table choices in this thread
    finally:
        V.set_choices_handler(previous)
    assert learner.gemm_table == "sm90.json"
    assert this_torch() is True  # torch 2.13 has both
