"""Write tests/data/td3-legacy/ with the pre-safetensors trainer (torch.save + SHA-256 trailer) and what resuming it
gave. Run at commit a05f302 (the trainer it needs is gone since): python tests/data/td3-legacy/make_fixture.py tests/data/td3-legacy"""
import json, shutil, sys, tempfile
from pathlib import Path
import torch
torch.set_num_threads(1)
from torchrl_ood.trainers import TD3Config
from torchrl_ood.trainers.td3 import train

def tiny(out, **kw):
    values = dict(total_frames=200, init_random_frames=50, frames_per_batch=50, batch_size=16, hidden_sizes=(8,),
                  eval_every=100, eval_episodes=1, checkpoint_every=100, buffer_size=1000, logger="none",
                  progress=False, out_dir=str(out))
    values.update(kw)
    return TD3Config.for_task("reacher", **values)

dest = Path(sys.argv[1]); dest.mkdir(parents=True, exist_ok=True)
run = Path(tempfile.mkdtemp())
first = train(tiny(run))
shutil.copy(run / "checkpoint.pt", dest / "checkpoint.pt")
shutil.copy(run / "config.json", dest / "config.json")
resumed = train(tiny(run, total_frames=300), resume=True)
fresh = train(tiny(Path(tempfile.mkdtemp()), total_frames=300))
(dest / "expected.json").write_text(json.dumps({
    "written_by": "python tests/data/td3-legacy/make_fixture.py tests/data/td3-legacy, run at commit a05f302 (the torch.save trainer)",
    "first_run": {"frames": first.frames, "updates": first.updates, "evals": first.evals},
    "resumed_to_300": {"frames": resumed.frames, "updates": resumed.updates, "evals": resumed.evals,
                       "final_eval_return": resumed.final_eval_return},
    "fresh_300": {"updates": fresh.updates, "evals": fresh.evals, "final_eval_return": fresh.final_eval_return},
}, indent=1) + "\n")
