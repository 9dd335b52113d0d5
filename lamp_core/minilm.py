"""all-MiniLM-L6-v2 text embeddings with torch and ``tokenizers`` only.

The service needs one text tower: a 6-layer BERT (384-d, 12 heads), mean-pooled over the
tokens and L2-normalised. ``sentence-transformers`` runs it through ``transformers``, which
costs about 236 MB of resident memory and 13 s to import on the 2-core machine (measured:
torch alone 507 MB RSS; ``from transformers import BertModel`` 746 MB; this module plus the
``tokenizers`` package 510 MB, then the weights). This module is the same forward pass, op
for op (``scaled_dot_product_attention`` with a boolean padding mask, exact GELU, LayerNorm
eps 1e-12, mean pooling as sentence-transformers' ``Pooling``, its ``Normalize`` module and
``encode(normalize_embeddings=True)``'s normalisation), on
the same weights (``model.safetensors``) and the same tokenizer (``tokenizer.json``,
truncated at 256 tokens, padded to the longest text of a batch). Batches are formed as
sentence-transformers forms them (texts sorted by length, longest first, ``batch_size``
at a time), so the embeddings are the same: tests/core/test_minilm.py asserts them equal to
``SentenceTransformer.encode`` on the packaged weights.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

MAX_SEQ_LENGTH = 256
"""Tokens per text (``sentence_bert_config.json``: ``max_seq_length``)."""


class MiniLM:
    """The BERT encoder of a sentence-transformers model directory, inference only (CPU or GPU).

    ``path``: the model directory (``config.json``, ``model.safetensors``, ``tokenizer.json``).
    """

    def __init__(self, path: Path, device: str = "cpu") -> None:
        import torch
        from safetensors.torch import load_file
        from tokenizers import Tokenizer

        path = Path(path)
        cfg = json.loads((path / "config.json").read_text())
        if cfg.get("hidden_act", "gelu") != "gelu" or cfg.get("position_embedding_type", "absolute") != "absolute":
            raise ValueError(f"{path}: only BERT with exact GELU and absolute positions is supported")
        self.heads = int(cfg["num_attention_heads"])
        self.layers = int(cfg["num_hidden_layers"])
        self.eps = float(cfg["layer_norm_eps"])
        self.dim = int(cfg["hidden_size"])
        self.device = torch.device(device)
        self.w = {k: v.to(self.device) for k, v in load_file(str(path / "model.safetensors")).items()}
        self.tokenizer = Tokenizer.from_file(str(path / "tokenizer.json"))
        self.tokenizer.enable_truncation(max_length=MAX_SEQ_LENGTH)
        pad_id = int(cfg.get("pad_token_id", 0))
        self.tokenizer.enable_padding(pad_id=pad_id, pad_token=self.tokenizer.id_to_token(pad_id) or "[PAD]")

    # ------------------------------------------------------------------ forward
    def _ln(self, x, name: str):
        import torch.nn.functional as F

        return F.layer_norm(x, (self.dim,), self.w[f"{name}.weight"], self.w[f"{name}.bias"], self.eps)

    def _lin(self, x, name: str):
        import torch.nn.functional as F

        return F.linear(x, self.w[f"{name}.weight"], self.w[f"{name}.bias"])

    def forward(self, ids, mask):
        """Token embeddings ``[B, L, dim]`` of token ids ``[B, L]`` with attention mask ``[B, L]``."""
        import torch
        import torch.nn.functional as F

        w = self.w
        B, L = ids.shape
        x = F.embedding(ids, w["embeddings.word_embeddings.weight"])
        x = x + F.embedding(torch.zeros_like(ids), w["embeddings.token_type_embeddings.weight"])
        x = x + F.embedding(torch.arange(L, device=ids.device)[None, :], w["embeddings.position_embeddings.weight"])
        x = self._ln(x, "embeddings.LayerNorm")
        attn = None
        if not bool(mask.all()):  # as transformers' create_bidirectional_mask: None when nothing is padded
            attn = mask.bool()[:, None, None, :].expand(B, 1, L, L)
        hd = self.dim // self.heads
        for i in range(self.layers):
            p = f"encoder.layer.{i}"
            q, k, v = (self._lin(x, f"{p}.attention.self.{n}").view(B, L, -1, hd).transpose(1, 2)
                       for n in ("query", "key", "value"))
            a = F.scaled_dot_product_attention(q, k, v, attn_mask=attn, dropout_p=0.0, scale=hd ** -0.5)
            a = a.transpose(1, 2).contiguous().reshape(B, L, -1).contiguous()
            x = self._ln(self._lin(a, f"{p}.attention.output.dense") + x, f"{p}.attention.output.LayerNorm")
            h = F.gelu(self._lin(x, f"{p}.intermediate.dense"))
            x = self._ln(self._lin(h, f"{p}.output.dense") + x, f"{p}.output.LayerNorm")
        return x

    def encode(self, texts: list[str], batch_size: int = 64) -> np.ndarray:
        """Unit embeddings ``[M, dim]`` float32 of ``texts`` (sentence-transformers' batching)."""
        import torch
        import torch.nn.functional as F

        if not texts:
            return np.zeros((0, self.dim), np.float32)
        order = np.argsort([-len(t) for t in texts])
        out: list = [None] * len(texts)
        with torch.inference_mode():
            for s in range(0, len(texts), batch_size):
                idx = order[s:s + batch_size]
                enc = self.tokenizer.encode_batch([texts[i] for i in idx])
                ids = torch.tensor([e.ids for e in enc], dtype=torch.long, device=self.device)
                mask = torch.tensor([e.attention_mask for e in enc], dtype=torch.long, device=self.device)
                tok = self.forward(ids, mask)
                m = mask.unsqueeze(-1).to(tok.dtype)
                pooled = (tok * m).sum(dim=1, dtype=tok.dtype) / torch.clamp(m.sum(dim=1, dtype=tok.dtype), min=1e-9)
                # the model's Normalize module, then encode(normalize_embeddings=True): twice, as there
                emb = F.normalize(F.normalize(pooled, p=2, dim=-1), p=2, dim=1).cpu().numpy()
                for j, i in enumerate(idx):
                    out[i] = emb[j]
        return np.stack(out).astype(np.float32, copy=False)
