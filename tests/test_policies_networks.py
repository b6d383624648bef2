"""The paper's Table 1 networks and the network registry."""

import pytest
import torch

from policies.errors import ConfigError, PolicyError, UnknownNetworkError
from policies.networks import QNetwork, get_network, list_networks

torch.set_num_threads(1)

TABLE1_CONV_OUTPUTS = {"drl1": [(32, 20, 20), (64, 9, 9)], "drl2": [(32, 20, 20), (64, 9, 9), (64, 7, 7)]}
TABLE1_FC_WIDTH = {"drl1": 256, "drl2": 512}


def _obs(batch: int = 2, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (batch, 4, 84, 84), dtype=torch.uint8, generator=g)


@pytest.mark.parametrize("name", ["drl1", "drl2"])
def test_layer_outputs_match_table1(name: str) -> None:
    net = get_network(name, 6)
    x = _obs().float() / 255
    convs = [m for m in net.trunk if isinstance(m, torch.nn.Conv2d)]
    shapes = []
    for layer in net.trunk:
        x = layer(x)
        if isinstance(layer, torch.nn.Conv2d):
            shapes.append(tuple(x.shape[1:]))
    assert shapes == TABLE1_CONV_OUTPUTS[name]
    assert [(c.kernel_size, c.stride) for c in convs][:2] == [((8, 8), (4, 4)), ((4, 4), (2, 2))]
    assert net.hidden(x).shape == (2, TABLE1_FC_WIDTH[name])
    assert net(_obs()).shape == (2, 6)


@pytest.mark.parametrize("name", ["drl1", "drl2"])
def test_output_is_linear_and_can_be_negative(name: str) -> None:
    torch.manual_seed(0)
    net = get_network(name, 12)
    assert isinstance(net.out, torch.nn.Linear) and net.out.out_features == 12
    with torch.no_grad():
        net.out.bias.fill_(-3.0)
        q = net(_obs(4))
    assert (q < 0).all()


def test_uint8_input_is_scaled_inside_the_network() -> None:
    net = get_network("drl1", 6)
    obs = _obs(3)
    with torch.no_grad():
        expected = net.out(net.hidden(net.trunk(obs.float() / 255.0)))
        got = net(obs)
    assert got.dtype == torch.float32
    torch.testing.assert_close(got, expected)


def test_bf16_autocast_keeps_float32_q_close_to_float32() -> None:
    torch.manual_seed(0)
    net = get_network("drl1", 6)
    with torch.no_grad():
        full, half = net(_obs(8)), net(_obs(8), bf16_autocast=True)
    assert half.dtype == torch.float32
    torch.testing.assert_close(half, full, atol=2e-2 * full.abs().max().item(), rtol=0)


def test_registry_lists_paper_networks_and_rejects_unknown() -> None:
    assert {"drl1", "drl2"} <= set(list_networks())
    with pytest.raises(UnknownNetworkError, match="drl1, drl2") as info:
        get_network("drl3", 6)
    assert isinstance(info.value, PolicyError) and isinstance(info.value, KeyError)
    assert "drl3" in str(info.value)


def test_zero_actions_is_refused() -> None:
    with pytest.raises(ConfigError, match="n_actions"):
        get_network("drl1", 0)


def test_networks_are_qnetworks_with_their_action_count() -> None:
    for name in list_networks():
        net = get_network(name, 7)
        assert isinstance(net, QNetwork) and net.n_actions == 7


def test_bfloat16_pixels_equal_scaling_in_float32_then_casting():
    from policies.networks import PIXEL_SCALE, scaled_pixels

    every_value = torch.arange(256, dtype=torch.uint8).reshape(1, 4, 8, 8).contiguous(memory_format=torch.channels_last)
    fast = scaled_pixels(every_value, bf16=True)
    assert fast.dtype == torch.bfloat16 and fast.is_contiguous(memory_format=torch.channels_last)
    assert torch.equal(fast, (every_value.float() * PIXEL_SCALE).to(torch.bfloat16))
    assert torch.equal(scaled_pixels(every_value), every_value.float() * PIXEL_SCALE)
