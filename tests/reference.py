"""Slow, obvious NumPy versions of the stages, for the tests to compare against.

They follow the paper's text literally (loops over particles and cells), in float64.
"""

import math

import numpy as np


def drop_radius(config, params, mass, n=1):
  r = np.cbrt(3.0 * mass / (2.0 * math.pi * float(params.rho) * max(n, 1)))
  return min(r / config.cell_size, config.max_radius)


def segment_distance(c, a, b):
  c, a, b = (np.asarray(v, np.float64) for v in (c, a, b))
  seg = b - a
  l2 = seg @ seg
  t = 0.0 if l2 == 0 else np.clip((c - a) @ seg / l2, 0.0, 1.0)
  return np.linalg.norm(c - (a + t * seg))


def stamps(config, params, particles):
  """Per particle, a dict cell -> stamp height (§5.1, §5.3, §5.4)."""
  p = {k: np.asarray(v) for k, v in vars(particles).items()}
  out = []
  for i in range(config.capacity):
    cells = {}
    if p["alive"][i]:
      n = int(p["n_hemispheres"][i])
      prims = []
      if n == 0:  # moving: capsule prev_pos -> pos
        r = max(drop_radius(config, params, p["mass"][i]), 0.75)
        prims.append((p["prev_pos"][i], p["pos"][i], r))
      else:
        r = drop_radius(config, params, p["mass"][i], n)
        for j in range(n):
          q = p["pos"][i] + p["offsets"][i, j]
          prims.append((q, q, r))
      for a, b, r in prims:
        lo = np.floor(np.minimum(a, b) - r).astype(int) - 1
        hi = np.ceil(np.maximum(a, b) + r).astype(int) + 1
        for y in range(lo[1], hi[1] + 1):
          for x in range(lo[0], hi[0] + 1):
            d = segment_distance((x, y), a, b)
            if r * r - d * d > 0:
              h = math.sqrt(r * r - d * d)
              cells[(x, y)] = max(cells.get((x, y), 0.0), h)
    out.append(cells)
  return out


def height_and_ids(config, params, state):
  """Max rule over all stamps on top of the previous H; owner = highest stamp."""
  h = np.asarray(state.height, np.float64).copy()
  best = np.zeros_like(h)
  ids = np.full(h.shape, -1, np.int64)
  for i, cells in enumerate(stamps(config, params, state.particles)):
    for (x, y), v in cells.items():
      if 0 <= x < config.width and 0 <= y < config.height and v > best[y, x]:
        best[y, x], ids[y, x] = v, i
  return np.maximum(h, best), ids, best


def smooth_and_erode(params, height, exempt):
  h = np.asarray(height, np.float64)
  H, W = h.shape
  p = np.pad(h, 1)
  box = np.zeros_like(h)
  for dy in range(3):
    for dx in range(3):
      box += p[dy:dy + H, dx:dx + W]
  box /= 9.0
  w = float(params.smoothing)
  s = h + w * (box - h)
  s[s < float(params.eps_h)] = 0.0
  out = s.copy()
  keep = math.exp(-float(params.erosion_rate) * float(params.dt))
  for y in range(H):
    for x in range(W):
      if s[y, x] > 0 and not exempt[y, x]:
        nbrs = [(y - 1, x), (y + 1, x), (y, x - 1), (y, x + 1)]
        if any(not (0 <= yy < H and 0 <= xx < W) or s[yy, xx] <= 0 for yy, xx in nbrs):
          out[y, x] = s[y, x] * keep
  return out * math.exp(-float(params.drain_rate) * float(params.dt))


def components(ids, alive, centres, kin=()):
  """Connected components of the §6 contact graph, as a list of sets of slots."""
  H, W = ids.shape
  n = len(alive)
  parent = list(range(n))

  def find(a):
    while parent[a] != a:
      parent[a] = parent[parent[a]]
      a = parent[a]
    return a

  def union(a, b):
    if (a, b) in kin or (b, a) in kin:
      return
    parent[find(a)] = find(b)

  for y in range(H):
    for x in range(W):
      a = ids[y, x]
      if a < 0:
        continue
      for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
          yy, xx = y + dy, x + dx
          if 0 <= yy < H and 0 <= xx < W and ids[yy, xx] >= 0 and ids[yy, xx] != a:
            union(a, ids[yy, xx])
  for i in range(n):  # a drop hidden under another overlaps its owner
    if alive[i]:
      x, y = np.round(centres[i]).astype(int)
      if 0 <= x < W and 0 <= y < H and ids[y, x] >= 0 and ids[y, x] != i:
        union(i, ids[y, x])
  groups = {}
  for i in range(n):
    if alive[i]:
      groups.setdefault(find(i), set()).add(i)
  return sorted(groups.values(), key=min)
