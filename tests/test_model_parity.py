"""Parity with the authors' PyTorch release: same weights, same inputs, same flows."""

import numpy as np

from evloc_jax.models import count_params, release

PTH = "fixtures/reference_raft/evloc_raft_seed0.pth"
IO = "fixtures/reference_raft/evloc_raft_seed0_io.npz"


def rel(a, b):
    return float(np.linalg.norm(np.asarray(a) - b) / np.linalg.norm(b))




def test_release_parity_every_iteration(shared_file):
    model, variables = release.load(shared_file(PTH))
    io = np.load(shared_file(IO))
    assert model.config.event_channels == 2 and not model.config.oam
    assert count_params(variables) == 6_308_704
    out = model.apply(variables, io["depth_nhwc"], io["event_nhwc"], iters=4, train=False)
    ref = io["flow_up_per_iter_nhwc"]
    assert out.flow_up.shape == ref.shape and out.aux is None
    errs = [rel(out.flow_up[i], ref[i]) for i in range(4)]
    assert max(errs) < 1e-4, errs
    assert rel(out.flow_low, io["flow_low_nhwc"]) < 1e-4
    # the flows are not trivially small: a wrong channel order would show
    assert np.abs(ref).mean() > 0.1


def test_release_batch_stats_are_used(shared_file):
    """The fixture's random running statistics reach batch_stats (not the defaults 0 / 1)."""
    sd = release.read_state_dict(shared_file(PTH))
    _, variables = release.load(shared_file(PTH))
    bs = variables["batch_stats"]["cnet"]["layer2_0"]["norm3"]
    np.testing.assert_array_equal(np.asarray(bs["mean"]), sd["cnet.layer2.0.norm3.running_mean"])
    np.testing.assert_array_equal(np.asarray(bs["var"]), sd["cnet.layer2.0.downsample.1.running_var"])
    assert np.abs(sd["cnet.norm1.running_mean"]).max() > 0
    k = sd["update_block.gru.convz1.weight"]  # (out, in, 1, 5) -> (1, 5, in, out)
    np.testing.assert_array_equal(
        np.asarray(variables["params"]["update_block"]["gru"]["convz1"]["kernel"]),
        np.transpose(k, (2, 3, 1, 0)))
