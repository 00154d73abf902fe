"""FrontalNet, LateralNet and JointMaskNet: shapes, presets, batched vs single, the lateral crop."""

from __future__ import annotations

import pytest
import torch

from shapemask_studio.core.nets import (DESCRIPTOR, N_COEFFS, OUTLINE, PROFILE, STANDARDIZED_CLIP, Branch, BranchArgs, Int8Linear,
                                        JointArgs, JointMaskNet, branch_args, fast_bf16_cpu, front_descriptors,
                                        head_profiles, int8_linear_available, mask_outline, mask_profiles,
                                        flip_view_profiles, quantize_linears, view_profiles)


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


@pytest.mark.parametrize("preset", ["cpu", "paper"])
@pytest.mark.parametrize("view", ["front", "lateral"])
def test_branch_shapes(preset, view):
    net = Branch(branch_args(preset, view)).eval()
    x = torch.rand(2, 1, 128, 128)
    with torch.no_grad():
        assert net.descriptor(x).shape == (2, DESCRIPTOR)
        assert net(x).shape == (2, N_COEFFS)
    # The paper's layers: 11x11 then 7x7, and nine 5x5 dense-block convolutions with growth rate 12.
    convs = [m for m in net.features if isinstance(m, torch.nn.Conv2d)]
    assert convs[0].kernel_size == (11, 11) and convs[1].kernel_size == (7, 7)
    dense = [m for m in net.modules() if isinstance(m, torch.nn.Conv2d) and m.kernel_size == (5, 5)]
    assert len(dense) == 9 and all(m.out_channels == 12 for m in dense)
    stride = 1 if preset == "paper" else 2
    assert convs[1].stride == (stride, stride)


def test_paper_preset_runs_at_full_resolution():
    assert Branch(branch_args("paper", "front")).features[0].stride == (1, 1)
    assert branch_args("paper", "lateral").crop_cols == 0
    with pytest.raises(ValueError, match="unknown preset"):
        branch_args("gpu", "front")


def test_joint_net_shapes_and_branches_share_nothing():
    f, lat = Branch(branch_args("cpu", "front")), Branch(branch_args("cpu", "lateral"))
    assert not {id(p) for p in f.parameters()} & {id(p) for p in lat.parameters()}
    joint = JointMaskNet().eval()
    with torch.no_grad():
        out = joint(f.descriptor(torch.rand(3, 1, 128, 128)), lat.descriptor(torch.rand(3, 1, 128, 128)))
    assert out.shape == (3, N_COEFFS)
    assert joint.mlp[0].in_features == 2 * DESCRIPTOR


def test_mask_profiles_sum_rows_columns_and_left_halves():
    x = torch.zeros(2, 1, 128, 128)
    x[0, 0, 10:20, 40:50] = 1.0  # a 10 x 10 block on the image's left
    x[1, 0, 30:34, 70:80] = 0.5  # half coverage, on the right
    p = mask_profiles(x)
    assert p.shape == (2, PROFILE) == (2, 3 * 128)
    rows, cols, left = p[:, :128], p[:, 128:256], p[:, 256:]
    assert rows[0, 10:20].eq(10).all() and rows[0].sum() == 100 and cols[0, 40:50].eq(10).all()
    torch.testing.assert_close(left[0], rows[0])  # all of it in the left half
    assert rows[1, 30:34].eq(5).all() and left[1].abs().sum() == 0  # none of it there
    torch.testing.assert_close(mask_profiles(x[:, 0]), p)  # (B, H, W) alike


def test_mask_outline_reads_edges_runs_and_gaps():
    x = torch.zeros(1, 1, 128, 128)
    x[0, 0, 10, 20:30] = 1.0  # an arm apart from the torso on the image's left ...
    x[0, 0, 10, 40:88] = 1.0  # ... the torso across the centre (column 64) ...
    x[0, 0, 10, 39] = 0.5  # ... with a half-covered edge pixel
    x[0, 0, 50, 50:60] = 1.0  # a row below the crotch: one leg each side of the centre
    x[0, 0, 50, 70:78] = 1.0
    o = mask_outline(x)
    assert o.shape == (1, OUTLINE) == (1, 6 * 128 + 2 * 128)
    left, right, run_l, run_r, gap_l, gap_r, top, bottom = o[0].reshape(8, 128)
    assert left[10] == 20 and right[10] == 128 - 88 and left[50] == 50 and right[50] == 128 - 78
    assert run_l[10] == 64 - 40 + 0.5 and run_r[10] == 88 - 64 and gap_l[10] == gap_r[10] == 0
    assert run_l[50] == run_r[50] == 0 and gap_l[50] == 64 - 60 and gap_r[50] == 70 - 64
    assert left[0] == right[0] == 128  # an empty row
    assert top[25] == 10 and bottom[25] == 127 - 10 and top[55] == 10 and bottom[55] == 127 - 50 and top[0] == 128
    torch.testing.assert_close(mask_outline(x[:, 0]), o)  # (B, H, W) alike
    args = JointArgs(profiles=True, outline=True)
    assert args.profile_width == PROFILE + OUTLINE
    assert head_profiles(x, args.profile_width).shape == (1, PROFILE + OUTLINE)
    torch.testing.assert_close(head_profiles(x, args.profile_width)[:, PROFILE:], o)
    torch.testing.assert_close(head_profiles(x, JointArgs(profiles=True).profile_width), mask_profiles(x))
    with pytest.raises(ValueError, match="outline needs profiles"):
        JointArgs(outline=True)


def test_joint_heads_with_profiles_three_layers_or_one():
    args = JointArgs(front_mirror=True, profiles=True, linear=True)
    net = JointMaskNet(args).eval()
    assert net.fc.in_features == args.in_width == 3 * DESCRIPTOR + 2 * PROFILE and not hasattr(net, "mlp")
    assert set(net.state_dict()) == {"in_shift", "in_scale", "fc.weight", "fc.bias"}
    layers = JointMaskNet(JointArgs(front_mirror=True, profiles=True)).eval()
    assert layers.mlp[0].in_features == args.in_width
    front, lateral = torch.rand(3, 2 * DESCRIPTOR), torch.rand(3, DESCRIPTOR)
    fp, lp = mask_profiles(torch.rand(3, 1, 128, 128)), mask_profiles(torch.rand(3, 1, 128, 128))
    with torch.no_grad():
        net.in_shift.uniform_(0, 1)
        net.in_scale.uniform_(1, 2)
        out = net(front, lateral, fp, lp)
        assert out.shape == (3, N_COEFFS)
        # batched as single, and the layer reads the standardized inputs
        single = torch.cat([net(front[i:i + 1], lateral[i:i + 1], fp[i:i + 1], lp[i:i + 1]) for i in range(3)])
        torch.testing.assert_close(out, single, rtol=1e-4, atol=1e-5)
        z = ((torch.cat([front, lateral, fp, lp], 1) - net.in_shift) / net.in_scale).clamp(-STANDARDIZED_CLIP,
                                                                                          STANDARDIZED_CLIP)
        torch.testing.assert_close(out, net.fc(z))
        assert layers(front, lateral, fp, lp).shape == (3, N_COEFFS)
    for head in (net, layers):
        with pytest.raises(ValueError, match="profiles"):
            head(front, lateral)
    # with the outline readings too: each view's profile is 384 + 1024 wide
    wide = JointMaskNet(JointArgs(front_mirror=True, profiles=True, outline=True, linear=True)).eval()
    assert wide.fc.in_features == 3 * DESCRIPTOR + 2 * (PROFILE + OUTLINE)
    x = torch.rand(3, 1, 128, 128)
    fp, lp = (head_profiles(x, wide.args.profile_width),) * 2
    with torch.no_grad():
        out = wide(front, lateral, fp, lp)
        single = torch.cat([wide(front[i:i + 1], lateral[i:i + 1], fp[i:i + 1], lp[i:i + 1]) for i in range(3)])
    torch.testing.assert_close(out, single, rtol=1e-4, atol=1e-5)


def test_a_residual_mlp_adds_its_correction_to_the_linear_head():
    args = JointArgs(front_mirror=True, profiles=True, outline=True, linear=True, residual=32)
    net = JointMaskNet(args).eval()
    assert net.res[0].in_features == args.in_width and net.res[-1].out_features == N_COEFFS
    front, lateral = torch.rand(3, 2 * DESCRIPTOR), torch.rand(3, DESCRIPTOR)
    fp, lp = (view_profiles(torch.rand(3, 1, 128, 128)),) * 2
    with torch.no_grad():
        z = net.inputs(front, lateral, fp, lp)
        # it starts at zero: the head is the linear layer alone until it is trained
        torch.testing.assert_close(net(front, lateral, fp, lp), net.fc(z))
        for layer in (net.res[0], net.res[3], net.res[6]):
            layer.weight.normal_(0, 0.1)
        out = net(front, lateral, fp, lp)
        torch.testing.assert_close(out, net.fc(z) + net.res(z))
        assert (out - net.fc(z)).abs().max() > 1e-3
        single = torch.cat([net(front[i:i + 1], lateral[i:i + 1], fp[i:i + 1], lp[i:i + 1]) for i in range(3)])
    torch.testing.assert_close(out, single, rtol=1e-4, atol=1e-5)
    # weights from before it have no such layers; the paper's three layers take none
    assert not hasattr(JointMaskNet(JointArgs(linear=True)), "res")
    with pytest.raises(ValueError, match="residual corrects the linear head"):
        JointArgs(residual=32)


def test_a_reading_that_barely_varied_in_training_cannot_throw_the_body():
    # (a column whose spread was floored at 1e-3 that a hand-drawn mask moves by 40 px: 4e4 spreads)
    args = JointArgs(front_mirror=True, profiles=True, outline=True, linear=True, residual=16)
    head = JointMaskNet(args).eval()
    branch = Branch(BranchArgs(readout=True, readout_mirror=True)).eval()
    front, lateral = torch.rand(2, 2 * DESCRIPTOR), torch.rand(2, DESCRIPTOR)
    fp, lp = (view_profiles(torch.rand(2, 1, 128, 128)),) * 2
    col = 2 * DESCRIPTOR + DESCRIPTOR + 400  # an outline reading of the frontal view
    with torch.no_grad():
        head.in_shift.copy_(torch.cat([front, lateral, fp, lp], 1)[0])
        head.in_scale.fill_(1e-3)
        branch.readout_shift.copy_(torch.cat([front, fp], 1)[0])
        branch.readout_scale.fill_(1e-3)
        for layer in (head.res[0], head.res[3], head.res[6]):
            layer.weight.normal_(0, 0.1)
        far, farther = fp.clone(), fp.clone()
        far[:, col - 3 * DESCRIPTOR] += 40.0
        farther[:, col - 3 * DESCRIPTOR] += 400.0
        z = head.inputs(front, lateral, far, lp)
        assert z.abs().max() <= STANDARDIZED_CLIP and z[:, col].abs().min() == STANDARDIZED_CLIP
        # past the clip a larger excursion changes nothing: the body stays where the clip holds it
        torch.testing.assert_close(head(front, lateral, far, lp), head(front, lateral, farther, lp))
        torch.testing.assert_close(branch.read_out(front, far), branch.read_out(front, farther))
        assert not torch.allclose(head(front, lateral, fp, lp), head(front, lateral, far, lp))


def test_front_descriptors_read_the_mask_and_its_mirror_image():
    net = Branch(branch_args("cpu", "front")).eval()
    x = torch.rand(3, 1, 128, 128)
    with torch.no_grad():
        d = front_descriptors(net, x)
        assert d.shape == (3, 2 * DESCRIPTOR)
        torch.testing.assert_close(d[:, :DESCRIPTOR], net.descriptor(x), rtol=1e-4, atol=1e-5)
        torch.testing.assert_close(d[:, DESCRIPTOR:], net.descriptor(x.flip(-1)), rtol=1e-4, atol=1e-5)
        assert front_descriptors(net, x, should_stop=lambda: True) is None
        # two calls at batch B (as a branch frozen at that batch runs) give the same descriptors
        torch.testing.assert_close(front_descriptors(net, x, together=False), d, rtol=1e-4, atol=1e-5)
        polls = []
        assert front_descriptors(net, x, should_stop=lambda: polls.append(1) or len(polls) > 4,
                                 together=False) is None  # a stop in the mirrored mask's call


def test_joint_head_with_the_mirrored_front():
    mirrored = JointMaskNet(JointArgs(front_mirror=True)).eval()
    plain = JointMaskNet().eval()
    assert mirrored.mlp[0].in_features == 3 * DESCRIPTOR and plain.mlp[0].in_features == 2 * DESCRIPTOR
    front, lateral = torch.rand(2, 2 * DESCRIPTOR), torch.rand(2, DESCRIPTOR)
    with torch.no_grad():
        assert mirrored(front, lateral).shape == (2, N_COEFFS)
        # a head without the mirrored front reads only the unmirrored half, so it takes either width
        torch.testing.assert_close(plain(front, lateral), plain(front[:, :DESCRIPTOR], lateral))
        with pytest.raises(RuntimeError):
            mirrored(front[:, :DESCRIPTOR], lateral)


@pytest.mark.parametrize("view", ["front", "lateral"])
def test_batched_and_single_agree(view):
    net = Branch(branch_args("cpu", view)).eval()
    x = torch.rand(5, 1, 128, 128)
    with torch.no_grad():
        batched = net(x)
        single = torch.cat([net(x[i:i + 1]) for i in range(len(x))])
        channels_last = net.to(memory_format=torch.channels_last)(x.contiguous(memory_format=torch.channels_last))
    torch.testing.assert_close(batched, single, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(batched, channels_last, rtol=1e-4, atol=1e-5)


def test_lateral_branch_reads_only_the_central_columns():
    args = branch_args("cpu", "lateral")
    assert args.crop_cols == 64 and args.first_stride_w == 1
    net = Branch(args).eval()
    x = torch.zeros(1, 1, 128, 128)
    x[..., 8:120, 52:76] = 1.0  # a profile
    y = x.clone()
    y[..., :, :30] = 1.0  # junk outside the central 64 columns
    z = x.clone()
    z[..., 40:80, 56:70] = 0.0  # a change inside them (a hole in the profile)
    with torch.no_grad():
        torch.testing.assert_close(net(x), net(y))
        assert not torch.allclose(net(x), net(z))


def test_old_checkpoints_without_the_crop_fields_still_build():
    old = {k: v for k, v in BranchArgs().__dict__.items() if k not in ("crop_cols", "first_stride_w")}
    net = Branch(BranchArgs(**old))
    assert net.args.crop_cols == 0 and net(torch.rand(1, 1, 128, 128)).shape == (1, N_COEFFS)


@pytest.mark.parametrize("mirror", [True, False])
def test_a_branch_readout_reads_its_descriptors_and_the_view_profiles(mirror):
    args = BranchArgs(readout=True, readout_mirror=mirror)
    assert args.readout_width == (2 if mirror else 1) * DESCRIPTOR + PROFILE + OUTLINE
    net = Branch(args).eval()
    assert {"readout.weight", "readout.bias", "readout_shift", "readout_scale"} <= set(net.state_dict())
    assert "readout.weight" not in Branch(BranchArgs()).state_dict()  # (files from before it lack these keys)
    with torch.no_grad():
        net.readout_shift.uniform_(-1, 1)
        net.readout_scale.uniform_(0.5, 2)
    x = torch.rand(3, 1, 128, 128)
    with torch.no_grad():
        d = front_descriptors(net, x)
        prof = view_profiles(x)
        out = net.read_out(d, prof)
        single = torch.cat([net.read_out(d[i:i + 1], prof[i:i + 1]) for i in range(3)])
        z = torch.cat([d if mirror else d[:, :DESCRIPTOR], prof], 1)
        want = net.readout(((z - net.readout_shift) / net.readout_scale).clamp(-STANDARDIZED_CLIP, STANDARDIZED_CLIP))
    assert out.shape == (3, N_COEFFS)
    torch.testing.assert_close(out, single)
    torch.testing.assert_close(out, want)
    torch.testing.assert_close(prof, torch.cat([mask_profiles(x), mask_outline(x)], 1))


def test_flipped_view_profiles_are_those_of_the_flipped_input():
    x = torch.rand(3, 1, 128, 128)
    x = torch.where(x > 0.6, 1.0, torch.where(x < 0.3, 0.0, x))  # covered, empty and part-covered pixels
    x[0, 0, :, :70] = 0  # a body off to one side
    p = view_profiles(x)
    torch.testing.assert_close(flip_view_profiles(p), view_profiles(x.flip(-1)), atol=1e-4, rtol=0)
    assert not torch.allclose(p, view_profiles(x.flip(-1)), atol=1e-2)
    torch.testing.assert_close(flip_view_profiles(flip_view_profiles(p)), p, atol=1e-4, rtol=0)


needs_int8 = pytest.mark.skipif(not int8_linear_available(), reason="this torch build lacks the int8 weight op")


@needs_int8
def test_int8_linear_follows_the_fp32_layer_and_ignores_the_batch():
    lin = torch.nn.Linear(320, 64)
    q = Int8Linear(lin)
    x = torch.randn(7, 320)
    with torch.no_grad():
        ref, out = lin(x), q(x)
        single = torch.cat([q(x[i:i + 1]) for i in range(len(x))])
    assert out.dtype == torch.float32 and out.shape == (7, 64)
    # int8 weights (one scale a row) and bf16 activations: about 1 % of the output's range
    assert (out - ref).abs().max() < 0.02 * ref.abs().max()
    torch.testing.assert_close(out, single)  # weight-only: a row's result does not depend on its batch
    # a quantized weight that is wrong (a scale per column, say) would be far off
    assert not torch.allclose(q(x), torch.nn.Linear(320, 64)(x), atol=0.1)
    with pytest.raises(ValueError, match="multiple of 16"):
        Int8Linear(torch.nn.Linear(300, 64))  # the op would crash on it
    mixed = quantize_linears(torch.nn.Sequential(torch.nn.Linear(320, 50), torch.nn.Linear(50, 8)))
    assert isinstance(mixed[0], Int8Linear) and isinstance(mixed[1], torch.nn.Linear)


@needs_int8
def test_quantize_linears_replaces_every_linear_and_keeps_the_output():
    branch = Branch(branch_args("cpu", "front")).eval()
    joint = JointMaskNet().eval()
    x = torch.rand(3, 1, 128, 128)
    with torch.no_grad():
        d_ref = branch.descriptor(x)
        ref = joint(d_ref, d_ref)
        quantize_linears(branch)
        quantize_linears(joint)
        d = branch.descriptor(x)
        out = joint(d, d)
    assert not [m for m in (*branch.modules(), *joint.modules()) if isinstance(m, torch.nn.Linear)]
    assert sum(isinstance(m, Int8Linear) for m in branch.modules()) == 4
    # a readout (the net's whole output, one small layer) stays fp32 where asked
    read = quantize_linears(Branch(BranchArgs(readout=True)), keep=("readout",))
    assert isinstance(read.readout, torch.nn.Linear) and isinstance(read.head, Int8Linear)
    torch.testing.assert_close(out, ref, rtol=0.05, atol=0.05 * float(ref.abs().max()))


def test_bf16_convolutions_give_nearly_the_fp32_descriptor():
    net = Branch(branch_args("cpu", "lateral")).eval()
    x = (torch.rand(2, 1, 128, 128) > 0.5).float()
    with torch.no_grad():
        ref, out = net.descriptor(x), net.descriptor(x, bf16_convs=True)
    assert out.dtype == torch.float32
    assert (out - ref).abs().max() < 0.05 * ref.abs().max() + 1e-3


def test_fast_bf16_cpu_obeys_the_override(monkeypatch):
    monkeypatch.setenv("SHAPEMASK_BF16", "0")
    assert fast_bf16_cpu() is False
    monkeypatch.setenv("SHAPEMASK_BF16", "1")
    assert fast_bf16_cpu() is True


def test_should_stop_is_polled_per_stage_and_changes_nothing_else():
    torch.manual_seed(0)
    net = Branch(branch_args("cpu", "front")).eval()
    x = torch.rand(2, 1, 128, 128)
    with torch.inference_mode():
        plain = net.descriptor(x)
        polls = []
        watched = net.descriptor(x, should_stop=lambda: polls.append(1) and False)
        assert torch.equal(plain, watched) and len(polls) == 1 + net.args.blocks  # the stem, each block
        assert net.descriptor(x, should_stop=lambda: True) is None
        # A caller's own autocast (training's) still applies to the trunk.
        with torch.autocast("cpu", dtype=torch.bfloat16):
            feats = []
            net.features[0].register_forward_hook(lambda m, i, o: feats.append(o.dtype))
            net.descriptor(x, should_stop=lambda: False)
            net.descriptor(x)
        assert feats == [torch.bfloat16, torch.bfloat16]


def test_a_bf16_trunk_gives_nearly_the_autocast_descriptor():
    torch.manual_seed(0)
    net = Branch(branch_args("cpu", "front")).eval()
    x = (torch.rand(2, 1, 128, 128) > 0.5).float()
    with torch.inference_mode():
        ref = net.descriptor(x, bf16_convs=True)
        assert not net.bf16_trunk
        net.to_bf16_trunk()
        assert net.bf16_trunk and net.fc[1].weight.dtype == torch.float32  # the fully connected layers stay
        out = net.descriptor(x, bf16_convs=True)
        assert out.dtype == torch.float32
        assert (out - ref).abs().max() < 0.05 * ref.abs().max() + 1e-3
        assert torch.equal(net.descriptor(x), out)  # the trunk's dtype decides, whatever the flag


@pytest.mark.parametrize("view", ["front", "lateral"])
@pytest.mark.parametrize("bf16", [False, True])
def test_frozen_graphs_give_the_modules_descriptor_and_still_stop(view, bf16):
    torch.manual_seed(0)
    net = Branch(branch_args("cpu", view)).eval()
    for m in net.modules():  # non-trivial batch-norm statistics, as trained weights have
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.2, 0.2)
            m.running_var.uniform_(0.5, 2.0)
    if bf16:
        net.to_bf16_trunk()
    x = (torch.rand(3, 1, 128, 128) > 0.5).float().contiguous(memory_format=torch.channels_last)
    with torch.inference_mode():
        eager = net.descriptor(x)
        net.freeze_for_inference(x[:1])
        frozen = net.descriptor(x)  # another batch size than the example's
        assert frozen.dtype == torch.float32 and frozen.shape == (3, 512)
        tol = 0.02 if bf16 else 1e-4
        assert (frozen - eager).abs().max() <= tol * eager.abs().max() + 1e-4
        polls = []
        assert net.descriptor(x, should_stop=lambda: polls.append(1) and False) is not None
        assert len(polls) == 1 + net.args.blocks
        assert net.descriptor(x, should_stop=lambda: True) is None
    assert "_frozen" not in str(list(net.state_dict()))  # the graphs are not part of the weights


def test_weights_that_give_nan_are_a_clear_error_not_a_broken_mesh(body_space):
    from shapemask_studio.core.errors import ShapeMaskError
    from shapemask_studio.core.inference import Predictor

    torch.manual_seed(0)
    front = Branch()
    with torch.no_grad():
        front.head.bias[3] = float("nan")  # one damaged number in the file
    p = Predictor(body_space, front, Branch(), JointMaskNet())
    mask = p.renderer.masks(body_space.mean, out_px=256)[0]
    with pytest.raises(ShapeMaskError, match="no finite body.*damaged"):
        p.predict(front=mask, net="frontal")
