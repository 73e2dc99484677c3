"""Slow, obvious NumPy versions of the stages, for the tests to compare against.

They follow the paper's text literally (loops over particles and cells), in float64.
"""

import math

import numpy as np


def cap(config, params, mass, n=1):
  """(contact radius a, sphere radius R, centre depth R cos theta), cells, of one of n
  equal spherical caps holding ``mass`` kg: V = pi/3 R^3 (2 + cos)(1 - cos)^2 and
  a = R sin theta, with a capped at max_radius (the same angle)."""
  th = float(params.contact_angle)
  volume = mass / (float(params.rho) * max(n, 1))
  R = np.cbrt(volume / (math.pi / 3.0 * (2 + math.cos(th)) * (1 - math.cos(th)) ** 2))
  a = min(R * math.sin(th) / config.cell_size, config.max_radius)
  R = a / math.sin(th)
  return a, R, R * max(math.cos(th), 0.0)


def drop_radius(config, params, mass, n=1):
  return cap(config, params, mass, n)[0]


def segment_distance(c, a, b):
  c, a, b = (np.asarray(v, np.float64) for v in (c, a, b))
  seg = b - a
  l2 = seg @ seg
  t = 0.0 if l2 == 0 else np.clip((c - a) @ seg / l2, 0.0, 1.0)
  return np.linalg.norm(c - (a + t * seg))


def stretch(config, params, vel):
  """(s, e): the stretch factor of a drop moving at ``vel`` cells/s and its unit
  direction (docs/paper.md, "Stretched drops"): aspect ratio A = s^2 = 1 + (A_max -
  1) tanh(U / (U_s (A_max - 1))), U the speed in m/s, A_max = max_stretch."""
  vel = np.asarray(vel, np.float64)
  speed = float(np.hypot(vel[0], vel[1]))
  room = config.max_stretch - 1.0
  if speed == 0 or room <= 0:
    return 1.0, np.array([0.0, 1.0])
  u = speed * config.cell_size
  aspect = 1.0 + room * math.tanh(u / (float(params.stretch_speed) * room))
  return math.sqrt(aspect), vel / speed


def stretched_distance(c, a, b, s, e):
  """Distance from cell c to the segment a -> b in the frame of a drop stretched by
  s along the unit vector e: coordinates (along e, across e), the along one divided
  by s and the across one multiplied by s, so that the ellipse of semi-axes r s
  along e and r / s across is the circle of radius r there."""
  n = np.array([-e[1], e[0]])
  frame = lambda v: np.array([np.dot(v, e) / s, np.dot(v, n) * s])
  return segment_distance(frame(np.asarray(c, np.float64)), frame(np.asarray(a, np.float64)),
                          frame(np.asarray(b, np.float64)))


def stamps(config, params, particles):
  """Per particle, a dict cell -> stamp height (§5.1, §5.3, §5.4; with
  ``config.stretch`` a moving drop's cap stretched along its velocity)."""
  p = {k: np.asarray(v) for k, v in vars(particles).items()}
  stretched = getattr(config, "stretch", False)
  out = []
  for i in range(config.capacity):
    cells = {}
    if p["alive"][i]:
      n = int(p["n_hemispheres"][i])
      prims = []
      s, e = 1.0, np.array([0.0, 1.0])
      if n == 0:  # moving: capsule prev_pos -> pos, at least 0.75 cells wide
        if stretched:
          s, e = stretch(config, params, p["vel"][i])
        r, R, c = cap(config, params, p["mass"][i])
        # The similar cap whose stretched width is 2 x 0.75 cells at least.
        if 0 < r < 0.75 * s:
          R, c, r = R * 0.75 * s / r, c * 0.75 * s / r, 0.75 * s
        prims.append((p["prev_pos"][i], p["pos"][i], r, R, c))
      else:
        r, R, c = cap(config, params, p["mass"][i], n)
        for j in range(n):
          q = p["pos"][i] + p["offsets"][i, j]
          prims.append((q, q, r, R, c))
      for a, b, r, R, c in prims:
        lo = np.floor(np.minimum(a, b) - r * s).astype(int) - 1
        hi = np.ceil(np.maximum(a, b) + r * s).astype(int) + 1
        for y in range(lo[1], hi[1] + 1):
          for x in range(lo[0], hi[0] + 1):
            if s == 1.0:
              d = segment_distance((x, y), a, b)
            else:
              d = stretched_distance((x, y), a, b, s, e)
            if d < r:  # inside the contact circle: the cap's height
              h = math.sqrt(R * R - d * d) - c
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


def smooth_and_erode(config, params, height, exempt, ids=None):
  """§5.2 as docs/paper.md reads it: diffusion weight from the physical smoothing
  coefficient, pinned (dry cells stay dry) unless the config says otherwise, the
  eps_h cut in metres, erosion of unexempt boundary cells at a receding speed."""
  h = np.asarray(height, np.float64)
  H, W = h.shape
  under = np.zeros(h.shape, bool) if ids is None else np.asarray(ids) >= 0
  l = config.cell_size
  x = float(params.drainage_length)
  if x > 0:  # Jeffreys drainage of the film: 1/h^2 += 2 rho g dt / (eta x), in metres
    k = 2 * float(params.rho) * float(params.gravity) * float(params.dt) / (
        float(params.viscosity) * x)
    hm = h * l
    h = np.where(under, h, h / np.sqrt(1 + k * hm * hm))
  box = np.zeros_like(h)
  for y in range(H):
    for x in range(W):
      total = 0.0
      for yy in range(y - 1, y + 2):
        for xx in range(x - 1, x + 2):
          inside = 0 <= yy < H and 0 <= xx < W
          # Pinned: a drop's cells and the film outside average apart.
          if inside and (not config.pinned_smoothing or under[yy, xx] == under[y, x]):
            total += h[yy, xx]
      box[y, x] = total / 9.0
  l, dt = config.cell_size, float(params.dt)
  w = min(1.0, 3.0 * float(params.smoothing) * dt / l ** 2)
  s = h + w * (box - h)
  if config.pinned_smoothing:
    s[h <= 0] = 0.0
  s[s < float(params.eps_h) / l] = 0.0
  keep = math.exp(-float(params.erosion_speed) * dt / l)
  return np.where(boundary_cells(s) & ~np.asarray(exempt, bool), s * keep, s)


def boundary_cells(h, wrap_x=False, wrap_y=False):
  """§5.2 (NOTES.md): wet cells with a dry 4-neighbour. Beyond an edge is dry; along
  a wrapped axis the neighbour is the cell across the seam. A NaN cell is neither
  wet nor dry."""
  h = np.asarray(h)
  H, W = h.shape
  out = np.zeros(h.shape, bool)
  for y in range(H):
    for x in range(W):
      if not h[y, x] > 0:
        continue
      for yy, xx in ((y - 1, x), (y + 1, x), (y, x - 1), (y, x + 1)):
        if wrap_y:
          yy %= H
        if wrap_x:
          xx %= W
        if not (0 <= yy < H and 0 <= xx < W) or h[yy, xx] <= 0:
          out[y, x] = True
  return out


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
