import json
import sys

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from torch import nn

from aml import AMLHead
from fusion import CrossAttentionFusion
from geometry.io.config import ConfigMixin, decode_config, encode_config


class Base(ConfigMixin):
    def __init__(self, a: int, b: tuple = (1, 2), *, c: float = 0.5, **extra) -> None:
        self.a_seen = self.config["a"]  # captured before the body runs


class Child(Base):
    def __init__(self, a: int, *, d: str = "x") -> None:
        super().__init__(a, c=2.0)


class NoInit(Base):
    pass


def test_captures_bound_arguments_with_defaults_and_kwargs():
    obj = Base(3, c=1.5, k=7)
    assert obj.config == {"a": 3, "b": (1, 2), "c": 1.5, "k": 7}
    assert obj.a_seen == 3


def test_most_derived_signature_records():
    assert Child(4).config == {"a": 4, "d": "x"}
    assert NoInit(5).config == {"a": 5, "b": (1, 2), "c": 0.5}


def test_encode_round_trip_through_json_with_a_class_argument():
    m = CrossAttentionFusion(8, 8, num_heads=2, variant="residual", norm_layer=nn.RMSNorm)
    data = json.loads(json.dumps(encode_config(m.config)))
    assert data["norm_layer"] == {"__class__": "torch.nn.modules.normalization:RMSNorm"}
    rebuilt = CrossAttentionFusion(**decode_config(data))
    assert isinstance(rebuilt.norm_spatial, nn.RMSNorm)


def test_unsaveable_values_name_the_argument():
    with pytest.raises(TypeError, match="'f'"):
        encode_config({"f": lambda: 0})
    with pytest.raises(TypeError, match="'x'"):
        encode_config({"x": float("nan")})

    class Local(nn.Module):
        pass

    with pytest.raises(TypeError, match="'norm_layer'"):
        encode_config({"norm_layer": Local})


def test_decode_refuses_untrusted_modules():
    with pytest.raises(ValueError, match="os"):
        decode_config({"x": {"__class__": "os:system"}})


@pytest.mark.parametrize(
    "path",
    [
        "geometry.io.atomic:os.system",  # traversal into what a trusted module imported
        "geometry.io.atomic:os",  # a module re-exported by a trusted one
        "geometry.io.checkpoint:nn",
        "examples.pipeline.__main__:main",  # application code is not trusted
        "examples.policies.multiview.modeling:MultiViewVLAPolicy",
        "examplesX:Thing",  # a prefix, not a package boundary
        "geometryX.evil:Thing",
        "torch.nnx:Linear",
        "torch:nn",
        "torch.nn.functional:relu",  # a function, not a class
        "torch.nn.modules.normalization:LayerNorm.__init__",
        "torch.nn.modules.normalization:LayerNorm.__class__",
        "fusion:CrossAttentionFusion",  # re-exported: named only where it is defined
        "geometry.io.config:ConfigMixin",  # a library class, but not an nn.Module
        "geometry.io.atomic:Path",
        "torch.nn.modules.linear:__builtins__",
        "torch.nn..modules:Linear",
        ":Linear",
        "torch.nn.modules.linear",
    ],
)
def test_decode_names_only_module_classes_where_they_are_defined(path):
    with pytest.raises(ValueError, match=r"config names|'__class__'"):
        decode_config({"norm_layer": {"__class__": path}})


@pytest.mark.parametrize("value", [{"__class__": 3}, {"__class__": ["os", "system"]}])
def test_decode_refuses_a_class_value_that_is_not_a_string(value):
    with pytest.raises(ValueError, match="'module:Name' string"):
        decode_config({"norm_layer": value})


def test_a_class_value_with_other_keys_is_refused():
    with pytest.raises(ValueError, match="no other keys"):
        decode_config({"x": {"__class__": "torch.nn.modules.linear:Linear", "args": [1]}})


def test_the_shell_command_of_a_crafted_config_never_runs(tmp_path, monkeypatch):
    m = CrossAttentionFusion(8, 8, num_heads=2, variant="residual")
    m.save_pretrained(tmp_path / "ckpt")
    path = tmp_path / "ckpt" / "config.json"
    config = json.loads(path.read_text())
    pwned = tmp_path / "pwned"
    config["norm_layer"] = {"__class__": "geometry.io.atomic:os.system"}
    config["semantic_dim"] = f"touch {pwned}"
    path.write_text(json.dumps(config))
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ValueError, match="norm_layer"):
        CrossAttentionFusion.from_pretrained(tmp_path / "ckpt")
    assert not pwned.exists()


def test_an_unknown_key_is_refused_before_any_value_is_decoded(tmp_path):
    head = AMLHead(2, 4, 8, hidden_dim=16, depth=1, num_heads=2)
    head.save_pretrained(tmp_path / "ckpt")
    path = tmp_path / "ckpt" / "config.json"
    config = json.loads(path.read_text())
    config["hook"] = {"__class__": "examples.pipeline.__main__:main"}
    path.write_text(json.dumps(config))
    before = set(sys.modules)
    with pytest.raises(ValueError, match="unknown init argument 'hook'"):
        AMLHead.from_pretrained(tmp_path / "ckpt")
    assert not {m for m in set(sys.modules) - before if m.startswith("examples")}


_NAMES = st.sampled_from(
    ["torch", "nn", "torch.nn", "torch.nn.modules", "torch.nn.modules.linear", "os", "sys",
     "system", "Linear", "LayerNorm", "geometry", "geometry.io", "geometry.io.atomic", "aml",
     "aml.head", "AMLHead", "examples", "examples.policies.multiview.modeling",
     "builtins", "eval", "__class__",
     "__init__", "__globals__", "subprocess", "Popen", "import_module", "importlib", "", "."]
)  # fmt: skip


@settings(max_examples=300, deadline=None)
@given(module=st.lists(_NAMES, min_size=1, max_size=3), name=st.lists(_NAMES, max_size=3))
def test_fuzz_a_decoded_class_is_always_a_trusted_module_class(module, name):
    path = ".".join(module) + ":" + ".".join(name)
    before = set(sys.modules)
    try:
        cls = decode_config({"x": {"__class__": path}})["x"]
    except ValueError:
        pass
    else:
        assert isinstance(cls, type) and issubclass(cls, nn.Module)
        assert cls.__module__ == path.split(":")[0] and cls.__qualname__ == path.split(":")[1]
        assert cls.__module__.split(".")[0] in {"torch", "aml", "g3t", "fusion", "geometry"}
    imported = {m.split(".")[0] for m in set(sys.modules) - before}
    assert imported <= {"torch", "aml", "g3t", "fusion", "geometry"}, imported


@pytest.mark.parametrize("path", ["torch.nn:NoSuchNorm", "geometry.no_such_module:Thing"])
def test_decode_of_a_missing_class_is_a_value_error_naming_it(path):
    with pytest.raises(ValueError, match=path.split(":")[-1]):
        decode_config({"norm_layer": {"__class__": path}})


def test_a_missing_class_in_a_checkpoint_names_the_file_and_the_argument(tmp_path):
    m = CrossAttentionFusion(8, 8, num_heads=2, variant="residual", norm_layer=nn.RMSNorm)
    m.save_pretrained(tmp_path)
    path = tmp_path / "config.json"
    config = json.loads(path.read_text())
    config["norm_layer"] = {"__class__": "torch.nn:NoSuchNorm"}
    path.write_text(json.dumps(config))
    with pytest.raises(ValueError, match=r"config\.json.*'norm_layer'.*NoSuchNorm"):
        CrossAttentionFusion.from_pretrained(tmp_path)
