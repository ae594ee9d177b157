"""Correctness on CUDA (skipped without it): what mmds switches on there, checked against the CPU /
float32 path from the same weights and inputs. Run by ``benchmarks/gpu_check.sh`` on a GPU machine.

* SAC's update under bf16 autocast (``precision``) vs float32, and with the loop's own generator;
* conv4 / sagan forward (channels-last as SAC runs them) and ``encoders.fold`` vs CPU;
* EGL rendering of a dm_control task through mmds' renderer on the GPU;
* GoT's attention (SDPA inside ``nn.TransformerEncoder``) vs CPU, float32 and bf16;
* the fused Adam mmds builds on CUDA vs the unfused step.

Exact float32 comparisons turn TF32 off (cuDNN convolutions and matmuls use it by default).
"""

from __future__ import annotations

import copy
import json
import os
import subprocess
import sys

import pytest
import torch

CUDA = torch.cuda.is_available()
needs_cuda = pytest.mark.skipif(not CUDA, reason="needs a CUDA device (torch.cuda.is_available() is False)")
RGB, DEPTH, GOAL = "observation.images.fixed", "observation.images.fixed_depth", "observation.goal"
SOFTWARE_GL = ("llvmpipe", "softpipe", "swrast", "software")


@pytest.fixture
def no_tf32():
    saved = torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = False
    yield
    torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = saved


def _sac_pair(pixels: bool):
    """A float32 SAC on cuda and a bf16 copy of it (same weights, optimiser state), as in test_eval."""
    from mmds import encoders
    from mmds.finetune.sac import SAC, SACConfig

    torch.manual_seed(0)
    enc = encoders.build("conv4", {RGB: 9}, (64, 64)) if pixels else None
    fp32 = SAC(50 if pixels else 100, 1, SACConfig(precision="fp32", actor_update_every=1), enc).to("cuda")
    bf16 = copy.deepcopy(fp32)
    bf16.cfg = SACConfig(precision="bf16", actor_update_every=1)
    bf16.set_precision(True)
    return fp32, bf16


def _sac_batch(pixels: bool, B: int = 64):
    g = torch.Generator().manual_seed(2)
    if pixels:
        obs, nxt = {RGB: torch.rand(B, 9, 64, 64, generator=g)}, {RGB: torch.rand(B, 9, 64, 64, generator=g)}
        obs, nxt = {RGB: obs[RGB].cuda()}, {RGB: nxt[RGB].cuda()}
    else:
        obs, nxt = torch.randn(B, 100, generator=g).cuda(), torch.randn(B, 100, generator=g).cuda()
    return (obs, (torch.rand(B, 1, generator=g) * 2 - 1).cuda(), (torch.rand(B, generator=g) * 10).cuda(),
            torch.ones(B, device="cuda"), nxt)


@needs_cuda
@pytest.mark.parametrize("pixels", [False, True])
def test_sac_bf16_update_on_cuda_matches_fp32(pixels, no_tf32):
    """One update under bf16 autocast (encoder channels-last, fused Adam) within 2% of float32's losses."""
    fp32, bf16 = _sac_pair(pixels)
    assert not fp32.bf16 and bf16.bf16
    if pixels:
        assert fp32.channels_last  # conv4 runs channels-last in SAC
    batch = _sac_batch(pixels)
    torch.manual_seed(1)  # the same random draws (shifts on CPU, actor noise on cuda) for both updates
    a = fp32.update(*batch)
    torch.manual_seed(1)
    b = bf16.update(*batch)
    for k in ("critic_loss", "actor_loss"):
        assert b[k] == pytest.approx(a[k], rel=2e-2), (k, a[k], b[k])
        assert torch.isfinite(torch.tensor(b[k]))
    for p in bf16.parameters():
        assert p.dtype == torch.float32 and p.device.type == "cuda"


@needs_cuda
def test_sac_update_on_cuda_with_the_loops_generator():
    """The SAC loop (sac_loop.py) passes the seed's ``torch.Generator()`` (a CPU one) to ``update`` and
    ``act`` whatever the device: both must run on cuda with it."""
    fp32, _ = _sac_pair(True)
    batch = _sac_batch(True)
    gen = torch.Generator().manual_seed(1)
    m = fp32.update(*batch, gen=gen)
    assert torch.isfinite(torch.tensor(m["critic_loss"]))
    a = fp32.act({RGB: batch[0][RGB][:1]}, gen=gen)
    assert a.shape == (1, 1) and a.device.type == "cuda"


@needs_cuda
@pytest.mark.parametrize("arch", ["conv4", "sagan"])
def test_encoder_forward_on_cuda_matches_cpu_and_fold(arch, no_tf32):
    from mmds import encoders

    torch.manual_seed(0)
    enc = encoders.build(arch, {RGB: 9}, (84, 84)).eval()
    x = torch.rand(16, 9, 84, 84, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        want = enc({RGB: x})
        gpu = copy.deepcopy(enc).to("cuda")
        got = gpu({RGB: x.cuda()})
        torch.testing.assert_close(got.cpu(), want, rtol=1e-3, atol=1e-4)
        # channels-last weights and inputs, as SAC runs a fine-tuned conv encoder
        cl = copy.deepcopy(enc).to("cuda", memory_format=torch.channels_last)
        got_cl = cl({RGB: x.cuda().to(memory_format=torch.channels_last)})
        torch.testing.assert_close(got_cl.cpu(), want, rtol=1e-3, atol=1e-4)
        folded = encoders.fold(gpu)
        assert next(folded.parameters()).device.type == "cuda"
        torch.testing.assert_close(folded({RGB: x.cuda()}).cpu(), want, rtol=1e-3, atol=1e-4)
        # bf16 autocast (SAC's features under precision=bf16): close, not equal
        with torch.autocast("cuda", dtype=torch.bfloat16):
            half = gpu({RGB: x.cuda()}).float().cpu()
    assert (half - want).abs().max() <= 0.05 * want.abs().max() + 1e-3


def _gl_strings(physics) -> tuple[str, str]:
    from OpenGL import GL

    with physics.contexts.gl.make_current() as ctx:
        return tuple(ctx.call(GL.glGetString, x).decode() for x in (GL.GL_VENDOR, GL.GL_RENDERER))


_SOFTWARE_FRAME = """
import json, os, sys
import numpy as np
from dm_control._render.pyopengl import egl_ext
from OpenGL import GL
import mmds
env = mmds.make_env("dmc:cartpole-swingup", modalities="rgb", size=84, seed=0)
obs, _ = env.reset(seed=0)
with env.physics.contexts.gl.make_current() as ctx:
    r = ctx.call(GL.glGetString, GL.GL_RENDERER).decode()
np.save(sys.argv[1], obs["images.fixed"])
print(json.dumps({"renderer": r, "devices": len(egl_ext.eglQueryDevicesEXT())}))
"""


def _software_frame(tmp_path, devices: int):
    """The same frame from an EGL device whose renderer is a software one (Mesa's llvmpipe), if any."""
    for i in range(min(devices, 4)):
        env = dict(os.environ, MUJOCO_GL="egl", MUJOCO_EGL_DEVICE_ID=str(i))
        out = tmp_path / f"frame{i}.npy"
        r = subprocess.run([sys.executable, "-c", _SOFTWARE_FRAME, str(out)], env=env, capture_output=True, text=True,
                           timeout=60)
        if r.returncode == 0 and any(s in json.loads(r.stdout.splitlines()[-1])["renderer"].lower()
                                     for s in SOFTWARE_GL):
            import numpy as np

            return np.load(out)
    return None


@needs_cuda
def test_egl_renders_on_the_gpu(tmp_path):
    pytest.importorskip("dm_control")
    import numpy as np
    from dm_control._render.pyopengl import egl_ext

    import mmds

    if os.environ.get("MUJOCO_GL", "egl") != "egl":
        pytest.skip(f"MUJOCO_GL={os.environ['MUJOCO_GL']}: this checks EGL")
    env = mmds.make_env("dmc:cartpole-swingup", modalities="rgb,depth", size=84, seed=0)
    obs, _ = env.reset(seed=0)
    vendor, renderer = _gl_strings(env.physics)
    if any(s in renderer.lower() for s in SOFTWARE_GL):
        pytest.skip(f"EGL picked no GPU device (renderer {renderer!r}, vendor {vendor!r}; "
                    f"MUJOCO_EGL_DEVICE_ID={os.environ.get('MUJOCO_EGL_DEVICE_ID')})")
    rgb, depth = obs["images.fixed"], obs["images.fixed_depth"]
    assert rgb.shape == (84, 84, 3) and rgb.dtype == np.uint8 and depth.shape == (84, 84)
    assert rgb.std() > 5 and 0 < rgb.mean() < 250  # a scene, not a blank buffer
    assert np.isfinite(depth).all() and depth.min() > 0
    for _ in range(5):
        obs, *_ = env.step(np.array([0.5], np.float32))
    assert not np.array_equal(obs["images.fixed"], rgb)  # the pole moved
    soft = _software_frame(tmp_path, len(egl_ext.eglQueryDevicesEXT()))
    if soft is not None:  # GPU vs llvmpipe rasterise differently: only loosely the same picture
        diff = np.abs(soft.astype(np.int16) - rgb.astype(np.int16))
        assert diff.mean() < 12 and (diff > 64).mean() < 0.05, (diff.mean(), (diff > 64).mean())


@needs_cuda
def test_got_attention_on_cuda_matches_cpu(no_tf32):
    from mmds import encoders

    torch.manual_seed(0)
    enc = encoders.build("got", {RGB: 3, DEPTH: 1}, (64, 80), rgb_noise=0.0)
    g = torch.Generator().manual_seed(1)
    obs = {RGB: torch.rand(8, 3, 64, 80, generator=g), DEPTH: torch.rand(8, 1, 64, 80, generator=g),
           GOAL: torch.rand(8, 2, generator=g) * 3}
    gpu = copy.deepcopy(enc).to("cuda")
    obs_gpu = {k: v.cuda() for k, v in obs.items()}
    for train in (False, True):  # eval + no_grad: the encoder layer's fast path; train: SDPA with autograd
        enc.train(train)
        gpu.train(train)
        with torch.set_grad_enabled(train):
            want, got = enc(obs), gpu(obs_gpu)
        torch.testing.assert_close(got.detach().cpu(), want.detach(), rtol=1e-3, atol=1e-4)
        if train:
            got.pow(2).sum().backward()
            want.pow(2).sum().backward()
            for (n, p), q in zip(enc.named_parameters(), gpu.parameters(), strict=True):
                torch.testing.assert_close(q.grad.cpu(), p.grad, rtol=1e-2, atol=1e-4, msg=n)
    gpu.eval()
    with torch.no_grad(), torch.autocast("cuda", dtype=torch.bfloat16):  # the flash / efficient kernels
        half = gpu(obs_gpu).float().cpu()
    enc.eval()
    with torch.no_grad():
        want = enc(obs)
    assert (half - want).abs().max() < 0.1, (half - want).abs().max()


@needs_cuda
def test_fused_adam_on_cuda_matches_unfused(no_tf32):
    from mmds import encoders
    from mmds.finetune.sac import adam

    torch.manual_seed(0)
    enc = encoders.build("conv4", {RGB: 9}, (64, 64)).to("cuda", memory_format=torch.channels_last)
    ref = copy.deepcopy(enc)
    opt = adam(enc.parameters(), lr=1e-3)
    assert opt.defaults.get("fused") is True, "mmds' adam() did not get the fused kernel on CUDA"
    plain = torch.optim.Adam(ref.parameters(), lr=1e-3, foreach=False)
    x = torch.rand(8, 9, 64, 64, device="cuda").to(memory_format=torch.channels_last)
    for _ in range(3):
        for m, o in ((enc, opt), (ref, plain)):
            o.zero_grad(set_to_none=True)
            m({RGB: x}).pow(2).mean().backward()
            o.step()
    for (n, p), q in zip(enc.named_parameters(), ref.parameters(), strict=True):
        assert torch.isfinite(p).all(), n
        torch.testing.assert_close(p, q, rtol=1e-5, atol=1e-6, msg=n)
    # the optimiser state survives a checkpoint round trip (moments kept in the weights' layout)
    from mmds.finetune.sac import SAC, SACConfig

    agent = SAC(enc.feature_dim, 1, SACConfig(hidden=16), encoders.build("conv4", {RGB: 9}, (64, 64))).to("cuda")
    batch = _sac_batch(True, B=8)
    torch.manual_seed(3)
    agent.update(*batch)
    state = agent.optim_state()
    agent.load_optim_state(copy.deepcopy(state))
    torch.manual_seed(4)
    m = agent.update(*batch)
    assert torch.isfinite(torch.tensor(m["critic_loss"]))
