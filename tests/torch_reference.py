"""A small PyTorch MAPF-GPT written from the architecture of MAPF-GPT (Andreychuk et al. 2025,
github.com/CognitiveAISystems/MAPF-GPT), not the official code.

Used by the parity tests and experiments/bench/mapf_gpt_vs_torch.py: random weights, saved in the official
checkpoint layout (``{'model': state_dict with '_orig_mod.' keys, 'model_args': ...}``), converted
and compared with the Flax port. Importing this module requires torch.
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F


class LayerNorm(nn.Module):
    """LayerNorm with a scale and no bias (bias=False), eps 1e-5."""

    def __init__(self, d):
        super().__init__()
        self.weight = nn.Parameter(torch.ones(d))

    def forward(self, x):
        return F.layer_norm(x, self.weight.shape, self.weight, None, 1e-5)


class SelfAttention(nn.Module):
    def __init__(self, d, n_head):
        super().__init__()
        self.c_attn = nn.Linear(d, 3 * d, bias=False)
        self.c_proj = nn.Linear(d, d, bias=False)
        self.n_head = n_head

    def forward(self, x):
        b, t, d = x.shape
        q, k, v = self.c_attn(x).split(d, dim=2)
        hd = d // self.n_head
        q = q.view(b, t, self.n_head, hd).transpose(1, 2)
        k = k.view(b, t, self.n_head, hd).transpose(1, 2)
        v = v.view(b, t, self.n_head, hd).transpose(1, 2)
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=None, dropout_p=0.0, is_causal=False)
        return self.c_proj(y.transpose(1, 2).contiguous().view(b, t, d))


class MLP(nn.Module):
    def __init__(self, d):
        super().__init__()
        self.c_fc = nn.Linear(d, 4 * d, bias=False)
        self.gelu = nn.GELU()  # exact erf form
        self.c_proj = nn.Linear(4 * d, d, bias=False)

    def forward(self, x):
        return self.c_proj(self.gelu(self.c_fc(x)))


class Block(nn.Module):
    def __init__(self, d, n_head):
        super().__init__()
        self.ln_1 = LayerNorm(d)
        self.attn = SelfAttention(d, n_head)
        self.ln_2 = LayerNorm(d)
        self.mlp = MLP(d)

    def forward(self, x):
        x = x + self.attn(self.ln_1(x))
        return x + self.mlp(self.ln_2(x))


class TorchMapfGPT(nn.Module):
    def __init__(self, n_layer, n_head, n_embd, vocab_size=67, block_size=256):
        super().__init__()
        self.model_args = dict(n_layer=n_layer, n_head=n_head, n_embd=n_embd, block_size=block_size,
                               bias=False, vocab_size=vocab_size, dropout=0.0)
        self.transformer = nn.ModuleDict(dict(
            wte=nn.Embedding(vocab_size, n_embd),
            wpe=nn.Embedding(block_size, n_embd),
            h=nn.ModuleList([Block(n_embd, n_head) for _ in range(n_layer)]),
            ln_f=LayerNorm(n_embd),
        ))
        self.lm_head = nn.Linear(n_embd, vocab_size, bias=False)
        self.transformer.wte.weight = self.lm_head.weight  # tied
        for name, p in self.named_parameters():
            if name.endswith("c_proj.weight"):
                nn.init.normal_(p, 0.0, 0.02 / math.sqrt(2 * n_layer))
            elif p.dim() == 2:
                nn.init.normal_(p, 0.0, 0.02)

    @torch.no_grad()
    def forward(self, idx):
        """idx (B, T) long -> logits (B, vocab) at the last position."""
        t = idx.shape[1]
        pos = torch.arange(t, device=idx.device)
        x = self.transformer.wte(idx) + self.transformer.wpe(pos)
        for block in self.transformer.h:
            x = block(x)
        x = self.transformer.ln_f(x)
        return self.lm_head(x[:, [-1], :])[:, 0]


def make_model(n_layer, n_head, n_embd, seed=0, ln_noise=0.0):
    """Random model; ``ln_noise`` perturbs the LayerNorm scales so a swapped LN would be caught."""
    torch.manual_seed(seed)
    m = TorchMapfGPT(n_layer, n_head, n_embd).eval()
    if ln_noise:
        with torch.no_grad():
            for name, p in m.named_parameters():
                if name.endswith("ln_1.weight") or name.endswith("ln_2.weight") or name.endswith("ln_f.weight"):
                    p.add_(ln_noise * torch.randn_like(p))
    return m


def official_checkpoint(model: TorchMapfGPT, compiled_prefix=True) -> dict:
    """The dict layout train.py saves (optimizer omitted: it is not read)."""
    sd = model.state_dict()
    if compiled_prefix:
        sd = {"_orig_mod." + k: v for k, v in sd.items()}
    return {"model": sd, "model_args": dict(model.model_args), "iter_num": 123,
            "best_val_loss": torch.tensor(0.5), "config": {"batch_size": 4}}
