"""The child network: the paper's head on a ResNet, frozen backbone BN, classes grown in place."""
import pytest
import torch
import torch.nn.functional as F

from quickseg_ros.networks import BACKBONES, PaperHead, ResNet, Segmenter, fold_batchnorm, upsample_bilinear


def test_backbones_give_the_four_stages_at_strides_4_to_32():
    x = torch.randn(1, 3, 64, 96)
    for name in BACKBONES:
        backbone = ResNet(name)
        features = backbone(x)
        assert [f.shape[-1] for f in features] == [24, 12, 6, 3]
        assert [f.shape[1] for f in features] == backbone.out_channels
    assert ResNet("resnet50").out_channels == [256, 512, 1024, 2048]


def test_head_merges_all_stages_at_stride_4():
    backbone = ResNet("resnet18_half")
    head = PaperHead(backbone.out_channels, 32)
    out = head(backbone(torch.randn(2, 3, 64, 96)))
    assert out.shape == (2, 32, 16, 24)
    # FSB = 1x1 conv + BN + ReLU on each stage, then on the concatenation (CEB)
    assert all(isinstance(block[0], torch.nn.Conv2d) and block[0].kernel_size == (1, 1) for block in head.smooth)
    assert head.merge[0].in_channels == 4 * 32


def test_segmenter_output_is_per_pixel_logits_at_input_size():
    model = Segmenter("resnet18_half", num_classes=4, head_channels=32)
    assert model(torch.randn(2, 3, 48, 64)).shape == (2, 4, 48, 64)


def test_backbone_batchnorm_stays_frozen_while_the_head_learns():
    model = Segmenter("resnet18_half", num_classes=3, head_channels=16)
    model.freeze_backbone_batchnorm(frozen_stages=1)
    model.train()
    bn = model.backbone.stages[2][0].bn1
    head_bn = model.head.merge[1]
    before = (bn.running_mean.clone(), head_bn.running_mean.clone())
    optimiser = torch.optim.SGD([p for p in model.parameters() if p.requires_grad], lr=0.1, momentum=0.9)
    loss = model(torch.randn(2, 3, 48, 64)).mean()
    loss.backward()
    optimiser.step()
    assert not bn.training and torch.equal(bn.running_mean, before[0]) and not bn.weight.requires_grad
    assert head_bn.training and not torch.equal(head_bn.running_mean, before[1])
    assert not any(p.requires_grad for p in model.backbone.stem.parameters())
    assert not any(p.requires_grad for p in model.backbone.stages[0].parameters())
    assert all(p.requires_grad for p in model.backbone.stages[1].parameters() if p.dim() > 1)


def test_growing_classes_keeps_old_weights_and_momentum():
    torch.manual_seed(0)
    model = Segmenter("resnet18_half", num_classes=3, head_channels=16)
    optimiser = torch.optim.SGD(model.parameters(), lr=0.01, momentum=0.9, weight_decay=1e-4)
    x, y = torch.randn(2, 3, 48, 64), torch.randint(0, 3, (2, 48, 64))
    torch.nn.functional.cross_entropy(model(x), y).backward()
    optimiser.step()
    old_weight = model.classifier.weight.detach().clone()
    old_momentum = optimiser.state[model.classifier.weight]["momentum_buffer"].clone()
    model.grow_classes(5, optimiser)
    assert model.num_classes == 5
    assert torch.equal(model.classifier.weight[:3], old_weight)
    assert torch.equal(optimiser.state[model.classifier.weight]["momentum_buffer"][:3], old_momentum)
    assert not optimiser.state[model.classifier.weight]["momentum_buffer"][3:].any()
    assert any(p is model.classifier.weight for g in optimiser.param_groups for p in g["params"])
    # training goes on, and the new classes receive gradients at once
    optimiser.zero_grad()
    torch.nn.functional.cross_entropy(model(x), torch.randint(0, 5, (2, 48, 64))).backward()
    assert model.classifier.weight.grad[3:].abs().sum() > 0
    optimiser.step()


def test_pspnet_baseline_keeps_stride_8_and_pools_a_pyramid():
    from quickseg_ros.networks import PSPNet

    model = PSPNet("resnet18_half", num_classes=3)
    features = model.backbone(torch.randn(1, 3, 64, 96))
    assert [f.shape[-1] for f in features] == [24, 12, 12, 12], "conv4_x and conv5_x dilate instead of striding"
    assert model.backbone.stages[3][0].conv1.dilation == (4, 4)
    assert model(torch.randn(2, 3, 64, 96)).shape == (2, 3, 64, 96)  # the 1x1 pool's BN needs 2 in training
    assert [level[0].output_size for level in model.pyramid] == [1, 2, 3, 6]


@pytest.mark.parametrize("shape,size", [((2, 5, 7, 9), (20, 31)), ((2, 4, 15, 20), (60, 80)), ((1, 3, 8, 10), (5, 4))])
@pytest.mark.parametrize("channels_last", [False, True])
def test_upsampling_by_matrix_products_equals_interpolate_in_values_and_gradients(shape, size, channels_last):
    x = torch.randn(*shape, dtype=torch.float64)
    if channels_last:
        x = x.contiguous(memory_format=torch.channels_last)
    x.requires_grad_(True)
    ours = upsample_bilinear(x, size)
    theirs = F.interpolate(x, size=size, mode="bilinear", align_corners=False)
    assert ours.shape == theirs.shape and ours.is_contiguous(memory_format=torch.channels_last) == channels_last
    upstream = torch.randn_like(theirs)
    (our_grad,) = torch.autograd.grad(ours, x, upstream)
    (their_grad,) = torch.autograd.grad(theirs, x, upstream)
    # the tap weights are float32: equal to float32 precision
    torch.testing.assert_close(ours, theirs, rtol=0, atol=1e-6)
    torch.testing.assert_close(our_grad, their_grad, rtol=0, atol=1e-5)


def test_upsampling_with_no_backward_to_come_is_interpolate_itself():
    x = torch.randn(1, 3, 6, 8)
    with torch.no_grad():
        assert torch.equal(upsample_bilinear(x.requires_grad_(True), (12, 16)),
                           F.interpolate(x, size=(12, 16), mode="bilinear", align_corners=False))


@pytest.mark.parametrize("backbone", ["resnet18_half", "resnet50"])
def test_folding_batchnorm_into_the_convolutions_keeps_the_networks_function(backbone):
    torch.manual_seed(0)
    model = Segmenter(backbone, num_classes=3, head_channels=16)
    for module in model.modules():  # statistics and affines that are not the identity
        if isinstance(module, torch.nn.BatchNorm2d):
            module.running_mean.uniform_(-0.5, 0.5)
            module.running_var.uniform_(0.5, 2.0)
            module.weight.data.uniform_(0.5, 1.5)
            module.bias.data.uniform_(-0.2, 0.2)
    model.eval()
    x = torch.randn(2, 3, 64, 96)
    with torch.no_grad():
        expected = model(x)
        folded = fold_batchnorm(model)
        assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in folded.modules())
        got = folded(x)
    torch.testing.assert_close(got, expected, rtol=1e-4, atol=1e-4 * float(expected.abs().max()))


def test_segmenter_logits_are_its_output_before_the_last_upsampling():
    model = Segmenter("resnet18_half", num_classes=4, head_channels=16).eval()
    x = torch.randn(1, 3, 96, 128)
    with torch.no_grad():
        logits = model.logits(x)
        assert logits.shape == (1, 4, 24, 32)
        torch.testing.assert_close(F.interpolate(logits, size=(96, 128), mode="bilinear", align_corners=False),
                                   model(x))
