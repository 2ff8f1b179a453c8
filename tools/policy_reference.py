"""Reference PyTorch modules for dlo-servo's ml_worker parity tests.

They follow docs/policy.md (robomimic 0.2.0 VisualCore with GroupNorm, diffusion_policy's
ConditionalUnet1D with FiLM, the LSTM material estimator of section 5) with the same module names, so
that `state_dict()` gives the keys RoboManipBaselines checkpoints have. Widths are parameters so that
the committed fixtures stay small; the code paths are the ones the full-size networks use.

Written from the specification for this project, not copied from those projects.
"""

import math

import torch
import torch.nn as nn
import torch.nn.functional as F


# --- ResNet18 (torchvision layout) -------------------------------------------------------------

class BasicBlock(nn.Module):
    def __init__(self, cin, cout, stride, norm):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.bn1 = norm(cout)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.bn2 = norm(cout)
        self.downsample = None
        if stride != 1 or cin != cout:
            self.downsample = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), norm(cout))

    def forward(self, x):
        idt = x if self.downsample is None else self.downsample(x)
        h = self.relu(self.bn1(self.conv1(x)))
        h = self.bn2(self.conv2(h))
        return self.relu(h + idt)


class ResNet18(nn.Module):
    """torchvision.models.resnet18 without weights; `width` 64 is the real network."""

    def __init__(self, width=64, norm=nn.BatchNorm2d):
        super().__init__()
        self.conv1 = nn.Conv2d(3, width, 7, 2, 3, bias=False)
        self.bn1 = norm(width)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        layers = []
        cin = width
        for i in range(4):
            cout = width << i
            stride = 1 if i == 0 else 2
            layers.append(nn.Sequential(BasicBlock(cin, cout, stride, norm), BasicBlock(cout, cout, 1, norm)))
            cin = cout
        self.layer1, self.layer2, self.layer3, self.layer4 = layers
        self.avgpool = nn.AdaptiveAvgPool2d(1)
        self.fc = nn.Linear(cin, 1000)

    def trunk(self, x):
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        return self.layer4(self.layer3(self.layer2(self.layer1(x))))


def group_norm(group_size):
    return lambda c: nn.GroupNorm(max(1, c // group_size), c)


# --- robomimic VisualCore ----------------------------------------------------------------------

class ResNet18Conv(nn.Module):
    def __init__(self, width, group_size):
        super().__init__()
        net = ResNet18(width, group_norm(group_size))
        self.nets = nn.Sequential(*list(net.children())[:-2])

    def forward(self, x):
        return self.nets(x)


class SpatialSoftmax(nn.Module):
    def __init__(self, cin, hf, wf, num_kp=32, temperature=1.0):
        super().__init__()
        self.nets = nn.Conv2d(cin, num_kp, 1)
        self.num_kp = num_kp
        self.register_buffer("temperature", torch.ones(1) * temperature)
        import numpy as np
        px, py = np.meshgrid(np.linspace(-1.0, 1.0, wf), np.linspace(-1.0, 1.0, hf))
        self.register_buffer("pos_x", torch.from_numpy(px.reshape(1, hf * wf)).float())
        self.register_buffer("pos_y", torch.from_numpy(py.reshape(1, hf * wf)).float())

    def forward(self, f):
        f = self.nets(f)
        b = f.shape[0]
        f = f.reshape(-1, f.shape[2] * f.shape[3])
        a = F.softmax(f / self.temperature, dim=-1)
        ex = torch.sum(self.pos_x * a, dim=1, keepdim=True)
        ey = torch.sum(self.pos_y * a, dim=1, keepdim=True)
        return torch.cat([ex, ey], 1).view(b, self.num_kp, 2)


class VisualCore(nn.Module):
    def __init__(self, width, group_size, crop_hw, feat=64, num_kp=32):
        super().__init__()
        self.backbone = ResNet18Conv(width, group_size)
        hf, wf = crop_hw
        for _ in range(5):
            hf, wf = (hf + 1) // 2, (wf + 1) // 2
        self.pool = SpatialSoftmax(width * 8, hf, wf, num_kp)
        self.nets = nn.Sequential(self.backbone, self.pool, nn.Flatten(1, -1), nn.Linear(2 * num_kp, feat))

    def forward(self, x):
        return self.nets(x)


class ObsEncoder(nn.Module):
    """robomimic ObservationEncoder: low-dim keys pass through, rgb keys get VisualCore + ReLU."""

    def __init__(self, shape_meta, width, group_size, crop_hw):
        super().__init__()
        self.keys = list(shape_meta)
        self.rgb = [k for k, v in shape_meta.items() if v["type"] == "rgb"]
        self.obs_nets = nn.ModuleDict({k: VisualCore(width, group_size, crop_hw) for k in self.rgb})
        self.crop_hw = crop_hw

    def forward(self, obs):
        feats = []
        for k in self.keys:
            x = obs[k]
            if k in self.rgb:
                h, w = x.shape[-2:]
                ch, cw = self.crop_hw
                top, left = int(round((h - ch) / 2.0)), int(round((w - cw) / 2.0))
                x = x[..., top:top + ch, left:left + cw]
                x = F.relu(self.obs_nets[k](x))
            feats.append(torch.flatten(x, 1))
        return torch.cat(feats, -1)


# --- ConditionalUnet1D ---------------------------------------------------------------------------

class SinusoidalPosEmb(nn.Module):
    def __init__(self, dim):
        super().__init__()
        self.dim = dim

    def forward(self, x):
        half = self.dim // 2
        emb = math.log(10000) / (half - 1)
        emb = torch.exp(torch.arange(half, device=x.device) * -emb)
        emb = x[:, None] * emb[None, :]
        return torch.cat((emb.sin(), emb.cos()), dim=-1)


class Conv1dBlock(nn.Module):
    def __init__(self, cin, cout, k, n_groups=8):
        super().__init__()
        self.block = nn.Sequential(nn.Conv1d(cin, cout, k, padding=k // 2), nn.GroupNorm(n_groups, cout), nn.Mish())

    def forward(self, x):
        return self.block(x)


class Rearrange(nn.Module):
    def forward(self, x):
        return x.unsqueeze(-1)


class ConditionalResidualBlock1D(nn.Module):
    def __init__(self, cin, cout, cond_dim, k, n_groups):
        super().__init__()
        self.blocks = nn.ModuleList([Conv1dBlock(cin, cout, k, n_groups), Conv1dBlock(cout, cout, k, n_groups)])
        self.out_channels = cout
        self.cond_encoder = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * cout), Rearrange())
        self.residual_conv = nn.Conv1d(cin, cout, 1) if cin != cout else nn.Identity()

    def forward(self, x, cond):
        out = self.blocks[0](x)
        e = self.cond_encoder(cond).reshape(cond.shape[0], 2, self.out_channels, 1)
        out = e[:, 0, ...] * out + e[:, 1, ...]
        out = self.blocks[1](out)
        return out + self.residual_conv(x)


class Downsample1d(nn.Module):
    def __init__(self, c):
        super().__init__()
        self.conv = nn.Conv1d(c, c, 3, 2, 1)

    def forward(self, x):
        return self.conv(x)


class Upsample1d(nn.Module):
    def __init__(self, c):
        super().__init__()
        self.conv = nn.ConvTranspose1d(c, c, 4, 2, 1)

    def forward(self, x):
        return self.conv(x)


class ConditionalUnet1D(nn.Module):
    def __init__(self, input_dim, global_cond_dim, down_dims, k=5, n_groups=8, dsed=128):
        super().__init__()
        all_dims = [input_dim] + list(down_dims)
        start = down_dims[0]
        cond_dim = dsed + global_cond_dim
        in_out = list(zip(all_dims[:-1], all_dims[1:]))
        mid = all_dims[-1]
        # Registration order of the reference: mid, step encoder, up, down, final.
        self.mid_modules = nn.ModuleList([
            ConditionalResidualBlock1D(mid, mid, cond_dim, k, n_groups),
            ConditionalResidualBlock1D(mid, mid, cond_dim, k, n_groups)])
        self.diffusion_step_encoder = nn.Sequential(
            SinusoidalPosEmb(dsed), nn.Linear(dsed, dsed * 4), nn.Mish(), nn.Linear(dsed * 4, dsed))
        self.up_modules = nn.ModuleList()
        for ind, (din, dout) in enumerate(reversed(in_out[1:])):
            is_last = ind >= (len(in_out) - 1)
            self.up_modules.append(nn.ModuleList([
                ConditionalResidualBlock1D(dout * 2, din, cond_dim, k, n_groups),
                ConditionalResidualBlock1D(din, din, cond_dim, k, n_groups),
                Upsample1d(din) if not is_last else nn.Identity()]))
        self.down_modules = nn.ModuleList()
        for ind, (din, dout) in enumerate(in_out):
            is_last = ind >= (len(in_out) - 1)
            self.down_modules.append(nn.ModuleList([
                ConditionalResidualBlock1D(din, dout, cond_dim, k, n_groups),
                ConditionalResidualBlock1D(dout, dout, cond_dim, k, n_groups),
                Downsample1d(dout) if not is_last else nn.Identity()]))
        self.final_conv = nn.Sequential(Conv1dBlock(start, start, k), nn.Conv1d(start, input_dim, 1))

    def forward(self, sample, timestep, global_cond):
        x = sample.transpose(1, 2)
        t = timestep
        if not torch.is_tensor(t):
            t = torch.tensor([t], dtype=torch.long)
        elif t.dim() == 0:
            t = t[None]
        t = t.expand(x.shape[0])
        feat = self.diffusion_step_encoder(t)
        feat = torch.cat([feat, global_cond], -1)
        h = []
        for res, res2, down in self.down_modules:
            x = res(x, feat)
            x = res2(x, feat)
            h.append(x)
            x = down(x)
        for m in self.mid_modules:
            x = m(x, feat)
        for res, res2, up in self.up_modules:
            x = torch.cat((x, h.pop()), dim=1)
            x = res(x, feat)
            x = res2(x, feat)
            x = up(x)
        x = self.final_conv(x)
        return x.transpose(1, 2)


class DummyMask(nn.Module):
    def __init__(self):
        super().__init__()
        self._dummy_variable = nn.Parameter()


class HybridImagePolicy(nn.Module):
    """The parameter layout of DiffusionUnetHybridImagePolicy (as RoboManipBaselines saves it)."""

    def __init__(self, shape_meta, width, group_size, crop_hw, down_dims, k, n_groups, dsed, n_obs_steps):
        super().__init__()
        self.obs_encoder = ObsEncoder(shape_meta, width, group_size, crop_hw)
        obs_dim = sum(v["shape"][0] for v in shape_meta.values() if v["type"] == "low_dim") + 64 * len(
            self.obs_encoder.rgb)
        action_dim = 7
        self.model = ConditionalUnet1D(action_dim, obs_dim * n_obs_steps, down_dims, k, n_groups, dsed)
        self.mask_generator = DummyMask()
        self._dummy_variable = nn.Parameter()
        self.n_obs_steps = n_obs_steps

    def global_cond(self, obs):
        """obs: key -> (B, To, ...) tensors; returns (B, To*Do)."""
        b = next(iter(obs.values())).shape[0]
        flat = {k: v[:, :self.n_obs_steps].reshape(-1, *v.shape[2:]) for k, v in obs.items()}
        return self.obs_encoder(flat).reshape(b, -1)


# --- material estimator ------------------------------------------------------------------------

class MaterialEstimator(nn.Module):
    """ResNet18 (avg-pooled) per camera + joint MLP → LSTM → attention → MLP, and the paper's
    ablations: `pooling` "last" (the LSTM's last hidden state) or "mean" (its mean over the
    window) instead of attention, and `proj_dim` (a Linear after each camera's ResNet,
    `image_projections.<i>`, narrowing the LSTM's input)."""

    def __init__(self, cams, width, hidden, attn_dim, cls_hidden, joint_dim=7, joint_feat=64, materials=4,
                 norm="batch", pooling="attention", proj_dim=None):
        super().__init__()
        normf = nn.BatchNorm2d if norm == "batch" else group_norm(16)
        self.image_encoders = nn.ModuleList()
        for _ in range(cams):
            r = ResNet18(width, normf)
            r.fc = nn.Identity()
            self.image_encoders.append(r)
        self.joint_mlp = nn.Sequential(nn.Linear(joint_dim, joint_feat), nn.ReLU(), nn.Linear(joint_feat, joint_feat),
                                       nn.ReLU())
        if proj_dim is not None:
            self.image_projections = nn.ModuleList([nn.Linear(width * 8, proj_dim) for _ in range(cams)])
        image_dim = proj_dim if proj_dim is not None else width * 8
        self.lstm = nn.LSTM(image_dim * cams + joint_feat, hidden, num_layers=1, batch_first=True)
        self.pooling = pooling
        if pooling == "attention":
            self.attn = nn.Sequential(nn.Linear(hidden, attn_dim), nn.Tanh(), nn.Linear(attn_dim, 1, bias=False))
        self.classifier = nn.Sequential(nn.Linear(hidden, cls_hidden), nn.ReLU(), nn.Dropout(0.1),
                                        nn.Linear(cls_hidden, materials))

    def frame(self, images, joints):
        parts = [torch.flatten(enc.avgpool(enc.trunk(img)), 1) for enc, img in zip(self.image_encoders, images)]
        if hasattr(self, "image_projections"):
            parts = [p(x) for p, x in zip(self.image_projections, parts)]
        parts.append(self.joint_mlp(joints))
        return torch.cat(parts, 1)

    def forward(self, frames):
        """frames: (B, T, I) → (probabilities (B, M), pooled (B, H))."""
        hs, _ = self.lstm(frames)
        if self.pooling == "last":
            ctx = hs[:, -1]
        elif self.pooling == "mean":
            ctx = hs.mean(1)
        else:
            e = self.attn(hs)  # (B, T, 1)
            a = torch.softmax(e, dim=1)
            ctx = (a * hs).sum(1)
        return torch.softmax(self.classifier(ctx), -1), ctx
