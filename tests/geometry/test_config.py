import json

import pytest
from torch import nn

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
