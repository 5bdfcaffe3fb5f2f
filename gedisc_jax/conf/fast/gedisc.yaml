# preset=fast, GeDISC's part: a small ring buffer (Table II's M = 64 batches of 327,680 samples would not fit a
# card: each stored batch of humanoid is ≈ 0.7 GB with its observations and next observations). Everything
# else is GeDISC's Table II preset (ε1 0.4, ε2 0.8, ε_b 0.45, J_IS penalty, value clip = ε1, no gradient clip).
num_batches: 4
minibatch_buckets: 3     # widths 1, 2, 4 batches
