"""Training in several processes (as `accelerate launch` starts them; gloo on the CPU)."""

import subprocess
import sys
import textwrap

import pytest

pytest.importorskip("accelerate")

WORKER = textwrap.dedent('''
    import sys
    from pathlib import Path

    import torch
    import torch.distributed as dist
    from torch import nn

    from tacimag.models.training import TrainSettings, run_training


    class Toy(nn.Module):
        """A linear fit whose loss depends on the batch each process draws."""

        def __init__(self):
            super().__init__()
            self.linear = nn.Linear(4, 1)
            self.unused = nn.Linear(2, 2)  # never gets a gradient: must not hang the reduce

        def compute_loss(self, batch, generator=None):
            return ((self.linear(batch["x"]) - batch["y"]) ** 2).mean()


    def sample_batch(rng):
        x = torch.as_tensor(rng.normal(size=(8, 4)), dtype=torch.float32)
        return {"x": x, "y": x.sum(dim=1, keepdim=True)}


    torch.manual_seed(0)
    model = Toy()
    settings = TrainSettings(steps=6, lr=1e-2, weight_decay=0.0, warmup_steps=0, ema_power=0.75,
                             mixed_precision="no", val_every=3, checkpoint_every=3,
                             keep_checkpoints=2, seed=0, device="cpu")
    out = Path(sys.argv[1])
    run_training(model, out, {"kind": "toy"}, settings, sample_batch,
                 export=lambda m, step, folder: None, progress=False)
    weights = torch.cat([p.detach().reshape(-1) for p in model.parameters()])
    gathered = [torch.zeros_like(weights) for _ in range(dist.get_world_size())]
    dist.all_gather(gathered, weights)
    start = torch.cat([p.detach().reshape(-1) for p in Toy().parameters()])
    if dist.get_rank() == 0:
        same = all(torch.equal(g, gathered[0]) for g in gathered)
        moved = not torch.equal(gathered[0], start)
        (out / "result.txt").write_text(f"{dist.get_world_size()} {same} {moved}")
    # leave the group before the interpreter exits: torn down at exit, gloo's threads
    # can abort a process ("terminate called without an active exception", seen under load)
    dist.barrier()
    dist.destroy_process_group()
''')


def test_two_processes_train_one_model(tmp_path):
    script = tmp_path / "worker.py"
    script.write_text(WORKER)
    out = tmp_path / "run"
    proc = subprocess.run(
        # what `accelerate launch --multi_gpu --num_processes 2` starts, on the CPU (gloo)
        [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
         str(script), str(out)],
        capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    # both processes took the same steps from their own batches; the run is one run
    assert (out / "result.txt").read_text() == "2 True True"
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == [
        "step_00000003", "step_00000006"]
    assert len((out / "log.jsonl").read_text().splitlines()) == 2  # written once, not twice
