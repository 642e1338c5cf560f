"""Throwaway probe (issue 52): diagnose.py wmfit with the batch's mean frame subtracted from the encoder's input.

    OMP_NUM_THREADS=1 python centre_probe.py RUN --updates 1500 --every 250

The encoder sees x - mean_batch(x) (x in [0, 1], the mean per pixel over the batch's B x T frames) instead of
x - 0.5; the decoder's target is unchanged. A batch statistic, so a probe only: acting sees one frame at a time."""
import sys
import world_model
import diagnose


def embed(self, obs):
    x = obs.float() / 255.0
    x = x - x.flatten(0, -4).mean(0)
    return self.encoder.net(x.reshape(-1, *x.shape[-3:])).reshape(*obs.shape[:-3], self.encoder.out_dim)


world_model.WorldModel.embed = embed
print("encoder input: the frame minus the batch's mean frame")
sys.argv.insert(1, "wmfit")
sys.exit(diagnose.main())
