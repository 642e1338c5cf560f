"""Throwaway probe (issue 52): diagnose.py wmfit with the image term of Eq. 8 weighted by W.

    OMP_NUM_THREADS=1 python recon_weight_probe.py W RUN --updates 1500 --every 250

Wraps WorldModel.terms: the loss is recomputed as pred_scale * mean(W * recon + rew + con)
+ dyn_scale * dyn + rep_scale * rep; W = 1 gives the project's loss. Nothing else changes."""
import sys
import world_model
import diagnose

W = float(sys.argv.pop(1))
_terms = world_model.WorldModel.terms


def terms(self, *args):
    out = _terms(self, *args)
    c = self.cfg
    out["loss"] = (c.pred_scale * (W * out["recon"] + out["rew"] + out["con"]).mean()
                   + c.dyn_scale * out["dyn"] + c.rep_scale * out["rep"])
    return out


world_model.WorldModel.terms = terms
print(f"image term weighted by {W}")
sys.argv.insert(1, "wmfit")
sys.exit(diagnose.main())
