import sys
import numpy as np
from safetensors.numpy import load_file

d = load_file(f"{sys.argv[1]}/downtown.safetensors")        # one file per data town
ep, st = d["episode_starts"], d["state_starts"]              # (E + 1,) step / state offsets
e = 0                                                        # episode 0:
bev = d["bev"][st[e]:st[e + 1]]                              # (T + 1, 15, H, W) u8 BEVs
actions = d["actions"][ep[e]:ep[e + 1]]                      # (T, 2) clean labels [steer, accel]
rewards, terminals = d["rewards"][ep[e]:ep[e + 1]], d["terminals"][ep[e]:ep[e + 1]]
obs, next_obs = bev[:-1], bev[1:]                            # s_t and s_{t+1} of every step
assert obs.shape[0] == actions.shape[0] == rewards.shape[0] and bev.dtype == np.uint8
print(len(ep) - 1, "episodes,", d["actions"].shape[0], "steps, BEV", d["bev"].shape[1:])
