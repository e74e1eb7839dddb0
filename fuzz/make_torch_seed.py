"""Writes the torch_zip fuzz seed: a small state_dict in torch's zip-pickle
format with the features the reader supports (f32, f16, bf16, f64, a
non-contiguous view, an OrderedDict of upstream-style keys)."""
import collections, torch
torch.manual_seed(0)
sd = collections.OrderedDict()
sd["inner_model.pos_emb"] = torch.randn(1, 3, 4)
sd["inner_model.tok_emb.weight"] = torch.randn(4, 2)
sd["inner_model.blocks.0.attn.mask"] = torch.tril(torch.ones(3, 3)).view(1, 1, 3, 3)
sd["half"] = torch.randn(3).half()
sd["bf16"] = torch.randn(2, 2).bfloat16()
sd["double"] = torch.randn(2).double()
sd["transposed"] = torch.randn(3, 2).t()
torch.save(sd, "fuzz/corpus/torch_zip/small.pth")
