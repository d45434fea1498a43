"""The user's install: run from a folder outside the repository against the installed wheel.

fit → tune → save → load → predict on a small regression, and the installed package is the wheel's
(its files lie in site-packages, its version is the one the wheel was built with).
"""

import sys
import tempfile
from pathlib import Path

import torch
from torch import nn

import laplace_toolkit as lt

expected_version = sys.argv[1]
where = Path(lt.__file__).resolve()
assert "site-packages" in where.parts, f"laplace_toolkit imported from {where}, not from the installed wheel"
assert lt.__version__ == expected_version, (lt.__version__, expected_version)

torch.manual_seed(0)
x = torch.rand(200, 1) * 6
y = torch.sin(x) + 0.1 * torch.randn(x.shape)
model = nn.Sequential(nn.Linear(1, 16), nn.Tanh(), nn.Linear(16, 1))
opt = torch.optim.Adam(model.parameters(), lr=0.02)
for _ in range(300):
    opt.zero_grad()
    nn.functional.mse_loss(model(x[:160]), y[:160]).backward()
    opt.step()
post = lt.fit_laplace(model, [(x[:160], y[:160])], progress=False)
result = lt.tune(post, [(x[160:], y[160:])])
with tempfile.TemporaryDirectory() as tmp:
    path = Path(tmp) / "posterior.pt"
    post.save(path)
    back = lt.load_posterior(path, model)
grid = torch.linspace(-2, 8, 50)[:, None]
a, b = post.predict(grid), back.predict(grid)
assert torch.equal(a.total_variance, b.total_variance)
assert bool((a.std[-5:].mean() > 2 * a.std[20:30].mean()))  # wider outside the data than on it
print(f"wheel {lt.__version__} from {where.parent}: {post.structure} posterior, tau={result.prior_precision:.3g}, "
      f"noise variance={result.noise_scale:.3g}; fit, tune, save, load, predict OK")
