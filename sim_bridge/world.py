"""The simulated robot in a PyBullet world (see :mod:`sim_bridge.params` for the model).

:class:`World` is handed a PyBullet client id (the handle is given, never owned) and a
shape; it builds the bodies, takes each module's eight actuator setpoints, steps, and
reports where every module's nodes, faces and centre are. It knows nothing of zenoh: the
bridge process and in-process experiments both drive it.

Geometry: module (row r, col c) has its centre at (c·side, −r·side); nodes sit on the grid
points around it. Node (i, j) is at ((i − ½)·side, (j − ½)·side): module (r, c) has nodes
(c, −r), (c+1, −r), (c, −r+1), (c+1, −r+1). Its link 1 (east) is the vertical link at i = c+1,
link 2 (west) at i = c, link 3 (north) the horizontal one at j = −r+1, link 4 (south) at j = −r.
"""
from __future__ import annotations

import math

import numpy as np
import pybullet as pb

from module_node.core.gait import ACTUATORS
from module_node.shapes import Shape, topology
from sim_bridge.params import MAX_PARTS, BodyParams

GROUND_GROUP, ROBOT_GROUP = 2, 1
#: The facing faces that latch: (slot of a, slot of b, [(a's corner, b's corner) for the two
#: node pairs]), corners as in :func:`module_corners` (0 SW, 1 SE, 2 NE, 3 NW). a's east
#: meets b's west, a's north b's south (the reverse pairs are the same with a and b swapped).
LATCH_FACES = ((0, 1, ((1, 0), (2, 3))), (2, 3, ((3, 0), (2, 1))))


def module_links(row: int, col: int) -> dict[int, tuple]:
    """Link key of each of the module's four links (keyed by link number 1-4)."""
    i, j = col, -row
    return {1: ("v", i + 1, j), 2: ("v", i, j), 3: ("h", i, j + 1), 4: ("h", i, j)}


def link_nodes(key) -> tuple[tuple[int, int], tuple[int, int]]:
    """(end 0 node, end 1 node): west→east for horizontal links, south→north for vertical."""
    kind, i, j = key
    return ((i, j), (i + 1, j)) if kind == "h" else ((i, j), (i, j + 1))


def end_of(toward: int) -> int:
    """Which end of a link lies toward direction ``toward``: east/north = 1, west/south = 0."""
    return 1 if toward in (1, 3) else 0


def part_group(part: int) -> int:
    """The collision group bit of a robot's part (part 0 keeps the one-robot bit)."""
    return ROBOT_GROUP if part == 0 else 1 << (part + 1)


def module_corners(row: int, col: int) -> tuple[tuple[int, int], ...]:
    """The module's four nodes: SW, SE, NE, NW."""
    return (col, -row), (col + 1, -row), (col + 1, -row + 1), (col, -row + 1)


class World:
    """A robot of ``shape`` on flat ground in PyBullet client ``client``.

    Adjacent modules share the link body on their common edge and the nodes at its ends
    (joined there by connectors). :meth:`detach` opens the connector between two adjacent
    modules: their shared link becomes one link each (each of its own module's mass), and a
    node they shared is split where no other attached module still joins them.

    A shape of several parts (robots that start apart) is built as such: each part collides
    with the others, and :meth:`latchable` / :meth:`attach` close a connector where two of
    them meet face to face (see :mod:`sim_bridge.params`, *Latch*).
    """

    def __init__(self, client: int, shape: Shape, params: BodyParams):
        self.c = client
        self.shape = shape
        self.p = params
        self.t = 0.0
        self.cut: set[frozenset[int]] = set()  # pairs of adjacent modules detached
        self.part_of = shape.part_of  # the part each module started in
        self.parts = shape.parts
        if self.parts > MAX_PARTS:
            raise ValueError(f"a world holds at most {MAX_PARTS} parts, got {self.parts}")
        self._merged = list(range(self.parts))  # union-find: parts latched into one robot
        self.latches: list[tuple[int, int, int, int]] = []  # (a, a's slot, b, b's slot)
        self._build()

    # ---- topology -----------------------------------------------------------------------
    def attached(self, a: int, b: int) -> bool:
        """Whether modules ``a`` and ``b`` share an edge whose connector is closed."""
        return b in self.shape.neighbours[a] and frozenset((a, b)) not in self.cut

    def neighbours(self) -> np.ndarray:
        """(N, 4) the module attached on each face (slot order), −1 where none is (read
        only: it changes only when a connector opens or latches)."""
        return self._neighbours

    def _topology(self) -> None:
        nb = topology(self.shape.neighbours, [tuple(p) for p in self.cut], self.latches)
        nb.setflags(write=False)
        self._neighbours = nb

    def _root(self, part: int) -> int:
        while self._merged[part] != part:
            part = self._merged[part]
        return part

    def latchable(self, node_xy: np.ndarray | None = None) -> list[tuple[int, int, int, int]]:
        """The connectors that latch now: (a, a's slot, b, b's slot) for every free face of a
        module that meets the opposite free face of a module of another part, both node
        pairs within ``latch_distance`` (each face once, the nearest first)."""
        if self.parts == 1:
            return []
        q = self.module_outlines(node_xy)
        nb, part = self._neighbours, self.part_of
        found = []
        for sa, sb, pairs in LATCH_FACES:
            A, B = np.flatnonzero(nb[:, sa] < 0), np.flatnonzero(nb[:, sb] < 0)
            if not len(A) or not len(B):
                continue
            d = np.maximum(*(np.linalg.norm(q[A, ca][:, None] - q[B, cb][None], axis=-1) for ca, cb in pairs))
            ok = (d <= self.p.latch_distance) & (part[A][:, None] != part[B][None])
            found += [(float(d[i, j]), int(A[i]), sa, int(B[j]), sb) for i, j in zip(*np.nonzero(ok))]
        out, taken = [], set()
        for _, a, sa, b, sb in sorted(found):
            if (a, sa) not in taken and (b, sb) not in taken:
                taken |= {(a, sa), (b, sb)}
                out.append((a, sa, b, sb))
        return out

    def attach(self, a: int, sa: int, b: int, sb: int) -> None:
        """Latch the connector between module ``a``'s face slot ``sa`` and ``b``'s ``sb``
        (from :meth:`latchable`): a connector ties each facing node pair, and the two
        robots no longer collide."""
        if self.part_of[a] == self.part_of[b] or self._neighbours[a, sa] >= 0 or self._neighbours[b, sb] >= 0:
            raise ValueError(f"modules {a} and {b} cannot latch there")
        self.latches.append((a, sa, b, sb))
        ra, rb = self._root(int(self.part_of[a])), self._root(int(self.part_of[b]))
        if ra != rb:
            self._merged[max(ra, rb)] = min(ra, rb)
            self._collision_masks()
        self._tie_latch(a, sa, b, sb)
        self._topology()

    def detach(self, a: int, b: int) -> None:
        """Open the connector between adjacent modules ``a`` and ``b`` now: the world is
        rebuilt with their shared link and nodes split, every body where it was and moving
        as it was, every actuator where it was and commanded as before."""
        if not self.attached(a, b):
            raise ValueError(f"modules {a} and {b} are not attached")
        saved = self._save()
        targets = {key: self.targets[i] for i, key in enumerate(self.link_keys)}
        self.cut.add(frozenset((a, b)))
        self._build()
        self._restore(saved)
        for i, key in enumerate(self.link_keys):
            self.targets[i] = targets[self._parent_key(key, targets)]
        self._command()

    def _body_keys(self, edge, owners):
        """The bodies of one grid edge: one shared by its (one or two) modules, or one per
        module once they are detached. Key: the edge's own key when it holds all of them."""
        mods = [m for m, _ in owners]
        if len(mods) == 2 and frozenset(mods) in self.cut:
            return [(edge + (m,), [(m, k)]) for m, k in owners]
        return [(edge, list(owners))]

    def _node_groups(self, n, modules: list[int]) -> list[list[int]]:
        """The modules at node ``n`` that share one node body: joined by an attached edge
        through ``n``, or touching only at the corner (nothing there to detach)."""
        group = {m: m for m in modules}

        def root(m):
            while group[m] != m:
                m = group[m]
            return m

        for x in modules:
            for y in modules:
                if x < y:
                    shares = y in self.shape.neighbours[x]
                    if not shares or self.attached(x, y):
                        group[root(y)] = root(x)
        out: dict[int, list[int]] = {}
        for m in modules:
            out.setdefault(root(m), []).append(m)
        return sorted(out.values())

    @staticmethod
    def _parent_key(key, among):
        """The key in ``among`` this body came from: itself, or its edge's shared body."""
        return key if key in among else key[:3]

    # ---- building -----------------------------------------------------------------------
    def _build(self) -> None:
        c, P = self.c, self.p
        self._topology()
        pb.resetSimulation(physicsClientId=c)
        pb.setGravity(0, 0, -P.gravity, physicsClientId=c)
        pb.setPhysicsEngineParameter(fixedTimeStep=P.dt, numSolverIterations=P.solver_iterations,
                                     numNonContactInnerIterations=P.non_contact_inner_iterations,
                                     deterministicOverlappingPairs=1, physicsClientId=c)
        plane = pb.createCollisionShape(pb.GEOM_PLANE, physicsClientId=c)
        self.ground = pb.createMultiBody(0, plane, physicsClientId=c)
        pb.changeDynamics(self.ground, -1, lateralFriction=P.ground_friction, physicsClientId=c)
        self._colliders: list[tuple[int, int, int]] = []  # (body, link, part) with a collision shape

        by_edge: dict[tuple, list[tuple[int, int]]] = {}  # grid edge -> [(module, link number)]
        at_node: dict[tuple[int, int], list[int]] = {}  # grid point -> modules there
        for m, (r, col) in enumerate(self.shape.cells):
            for k, key in module_links(r, col).items():
                by_edge.setdefault(key, []).append((m, k))
            for n in module_corners(r, col):
                at_node.setdefault(n, []).append(m)
        owners: dict[tuple, list[tuple[int, int]]] = {}  # link body key -> [(module, link number)]
        for edge in sorted(by_edge):
            owners.update(self._body_keys(edge, by_edge[edge]))
        self.link_keys = sorted(owners)
        self.owners = owners
        self.edge_of = {key: key[:3] for key in self.link_keys}
        group_of: dict[tuple[int, int], list[tuple[tuple, list[int]]]] = {}  # grid point -> node bodies
        for n, mods in at_node.items():
            groups = self._node_groups(n, mods)
            group_of[n] = [(n if len(groups) == 1 else n + (g[0],), g) for g in groups]
        node_owners = {key: len(g) for lst in group_of.values() for key, g in lst}
        ends: dict[tuple, list[tuple[tuple, int]]] = {}  # node body key -> [(link key, end)]
        for key in self.link_keys:
            mods = {m for m, _ in owners[key]}
            for e, n in enumerate(link_nodes(self.edge_of[key])):
                for nkey, g in group_of[n]:
                    if mods <= set(g):
                        ends.setdefault(nkey, []).append((key, e))
        self.node_keys = sorted(ends)
        self._node_of = {(m, n): nkey for n, lst in group_of.items() for nkey, g in lst for m in g}
        foot_of = {n: lst[0] for n, lst in ends.items()}  # the link end that carries the node

        node_shape = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=P.node_half, physicsClientId=c)
        housing_shape = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=P.housing_half, physicsClientId=c)
        z0 = P.housing_half[2]
        self.bodies: dict[tuple, int] = {}
        self.node_at: dict[tuple[int, int], tuple[int, int]] = {}  # node -> (body, link index)
        orientations = {}
        for key in self.link_keys:
            kind = key[0]
            n_own = len(owners[key])
            mods = {m for m, _ in owners[key]}
            na, nb = link_nodes(self.edge_of[key])
            pa, pb_ = self._node_xy0(na), self._node_xy0(nb)
            na, nb = (next(k for k, g in group_of[x] if mods <= set(g)) for x in (na, nb))
            orn = pb.getQuaternionFromEuler([0, 0, 0.0 if kind == "h" else math.pi / 2])
            masses, shapes, positions, parents, types, axes = [], [], [], [], [], []
            for e, n in ((0, na), (1, nb)):
                sign = -1.0 if e == 0 else 1.0
                foot = foot_of[n] == (key, e)
                tip_mass = P.rod_mass * n_own * 0.5 + (P.node_mass * node_owners[n] if foot else 0.0)
                # slide (actuated, along the link), then lift (free, vertical), then the tip
                masses += [0.5 * P.rod_mass * n_own, tip_mass]
                shapes += [-1, node_shape if foot else -1]
                positions += [[sign * P.side / 2, 0, 0], [0, 0, 0]]
                parents += [0, len(masses) - 1]
                types += [pb.JOINT_PRISMATIC, pb.JOINT_PRISMATIC]
                axes += [[sign, 0, 0], [0, 0, 1]]
            nl = len(masses)
            body = pb.createMultiBody(
                P.housing_mass * n_own, housing_shape,
                basePosition=[*(0.5 * (pa + pb_)), z0], baseOrientation=orn,
                linkMasses=masses, linkCollisionShapeIndices=shapes,
                linkVisualShapeIndices=[-1] * nl, linkPositions=positions,
                linkOrientations=[[0, 0, 0, 1]] * nl,
                linkInertialFramePositions=[[0, 0, 0]] * nl,
                linkInertialFrameOrientations=[[0, 0, 0, 1]] * nl,
                linkParentIndices=parents, linkJointTypes=types, linkJointAxis=axes,
                physicsClientId=c)
            pb.changeDynamics(body, -1, lateralFriction=P.robot_friction, physicsClientId=c)
            part = int(self.part_of[owners[key][0][0]])
            self._colliders.append((body, -1, part))
            inertia = (2 * P.rod_half) ** 2 / 6
            for li in range(nl):
                if shapes[li] < 0:  # no collision shape: give the rods a small cube's inertia
                    pb.changeDynamics(body, li, localInertiaDiagonal=[masses[li] * inertia] * 3,
                                      physicsClientId=c)
            for e, n in ((0, na), (1, nb)):
                slide, tip = 2 * e, 2 * e + 1
                if foot_of[n] == (key, e):
                    self.node_at[n] = (body, tip)
                    pb.changeDynamics(body, tip, lateralFriction=P.robot_friction, physicsClientId=c)
                    self._colliders.append((body, tip, part))
                pb.setJointMotorControl2(body, tip, pb.VELOCITY_CONTROL, force=0, physicsClientId=c)
                pb.changeDynamics(body, slide, jointLowerLimit=0.0, jointUpperLimit=P.max_extension,
                                  physicsClientId=c)
                # maxVelocity can only be set here; later array commands keep it.
                pb.setJointMotorControl2(body, slide, pb.POSITION_CONTROL, targetPosition=0.0,
                                         force=P.actuator_force, maxVelocity=P.vmax, physicsClientId=c)
            self.bodies[key] = body
            orientations[key] = orn
        for n, lst in ends.items():  # corners: tie every other rod tip at a node to it
            nbody, nlink = self.node_at[n]
            node_orn = orientations[foot_of[n][0]]
            for key, e in lst:
                if (key, e) == foot_of[n]:
                    continue
                rel = pb.multiplyTransforms([0, 0, 0], pb.invertTransform([0, 0, 0], node_orn)[1],
                                            [0, 0, 0], orientations[key])[1]
                cid = pb.createConstraint(self.bodies[key], 2 * e + 1, nbody, nlink, pb.JOINT_FIXED,
                                          [0, 0, 0], [0, 0, 0], [0, 0, 0],
                                          parentFrameOrientation=[0, 0, 0, 1],
                                          childFrameOrientation=rel, physicsClientId=c)
                # A tip whose link shares a module with the node's carrier is that module's own
                # corner (stiff); otherwise the tie stands for the connector between two modules'
                # coincident nodes, which slips (and is pulled back) above inter_module_force.
                own = {m for m, _ in owners[key]} & {m for m, _ in owners[foot_of[n][0]]}
                force = P.corner_force if own else P.inter_module_force
                pb.changeConstraint(cid, maxForce=force, physicsClientId=c)
        self._node_orn = {n: orientations[foot_of[n][0]] for n in ends}
        self._collision_masks()
        self._command_tables()
        for latch in self.latches:  # rebuilt after a detach: the latched connectors again
            self._tie_latch(*latch)
        self.targets = np.zeros((len(self.link_keys), 2))

    def _collision_masks(self) -> None:
        """The ground collides with every part; a part with the parts it is not latched to
        (one robot: with the ground only, as it always did)."""
        c = self.c
        bits = [part_group(p) for p in range(self.parts)]
        pb.setCollisionFilterGroupMask(self.ground, -1, GROUND_GROUP, sum(bits), physicsClientId=c)
        masks = [GROUND_GROUP + sum(bits[q] for q in range(self.parts) if self._root(q) != self._root(p))
                 for p in range(self.parts)]
        for body, link, part in self._colliders:
            pb.setCollisionFilterGroupMask(body, link, bits[part], masks[part], physicsClientId=c)

    def _tie_latch(self, a: int, sa: int, b: int, sb: int) -> None:
        """A connector between each node pair of a latched face."""
        pairs = next(pr for x, y, pr in LATCH_FACES if (x, y) == (sa, sb))
        for ca, cb in pairs:
            ka, kb = (self.node_keys[self.module_nodes[m][k]] for m, k in ((a, ca), (b, cb)))
            (ba, la), (bb, lb) = self.node_at[ka], self.node_at[kb]
            rel = pb.multiplyTransforms([0, 0, 0], pb.invertTransform([0, 0, 0], self._node_orn[kb])[1],
                                        [0, 0, 0], self._node_orn[ka])[1]
            cid = pb.createConstraint(ba, la, bb, lb, pb.JOINT_FIXED, [0, 0, 0], [0, 0, 0], [0, 0, 0],
                                      parentFrameOrientation=[0, 0, 0, 1], childFrameOrientation=rel,
                                      physicsClientId=self.c)
            pb.changeConstraint(cid, maxForce=self.p.inter_module_force, physicsClientId=self.c)

    def _node_xy0(self, n) -> np.ndarray:
        return (np.array(n, float) - 0.5) * self.p.side

    def _command_tables(self) -> None:
        """Which module setpoint (module, actuator index) drives which (link, end)."""
        index = {k: i for i, k in enumerate(self.link_keys)}
        body_of = {(m, k): key for key, own in self.owners.items() for m, k in own}
        rows = []  # (link index, end, module, actuator index)
        for m in range(self.shape.n):
            for a, (li, toward) in enumerate(ACTUATORS):
                rows.append((index[body_of[(m, li)]], end_of(toward), m, a))
        self._rows = np.array(rows, dtype=np.int64)
        self._count = np.zeros((len(self.link_keys), 2))
        np.add.at(self._count, (self._rows[:, 0], self._rows[:, 1]), 1.0)
        # Module m's node indices in the order SW, SE, NE, NW (for its outline and faces).
        nidx = {n: i for i, n in enumerate(self.node_keys)}
        self.module_nodes = np.array([[nidx[self._node_of[(m, n)]] for n in module_corners(r, col)]
                                      for m, (r, col) in enumerate(self.shape.cells)])

    # ---- driving ------------------------------------------------------------------------
    def set_setpoints(self, setpoints: np.ndarray, active: np.ndarray | None = None) -> None:
        """Command every actuator. ``setpoints`` (N, 8), order ``ACTUATORS``.

        Where two modules drive one shared link end, the end gets the mean of their
        setpoints (coordinated modules agree, so the mean changes nothing). ``active`` (N,)
        False for a module that gives no setpoints (dead): it drives nothing, and an end
        nobody drives holds where it is.
        """
        sp = np.clip(np.asarray(setpoints, float), 0.0, self.p.max_extension)
        rows = self._rows
        weight = np.ones(len(rows)) if active is None else np.asarray(active, float)[rows[:, 2]]
        acc = np.zeros_like(self._count)
        cnt = np.zeros_like(self._count)
        np.add.at(acc, (rows[:, 0], rows[:, 1]), sp[rows[:, 2], rows[:, 3]] * weight)
        np.add.at(cnt, (rows[:, 0], rows[:, 1]), weight)
        self.targets = np.where(cnt > 0, acc / np.maximum(cnt, 1e-12), self.targets)
        self._command()

    def _command(self) -> None:
        """Send every actuator its target."""
        for li, key in enumerate(self.link_keys):
            pb.setJointMotorControlArray(self.bodies[key], [0, 2], pb.POSITION_CONTROL,
                                         targetPositions=list(self.targets[li]),
                                         forces=[self.p.actuator_force] * 2,
                                         positionGains=[1.0, 1.0], physicsClientId=self.c)

    def _save(self) -> dict:
        """Every body's pose, velocity and joint states, by link key."""
        out = {}
        for key, body in self.bodies.items():
            c = self.c
            out[key] = (pb.getBasePositionAndOrientation(body, physicsClientId=c),
                        pb.getBaseVelocity(body, physicsClientId=c),
                        [s[:2] for s in pb.getJointStates(body, [0, 1, 2, 3], physicsClientId=c)])
        return out

    def _restore(self, saved: dict) -> None:
        """Put every body where the body it came from was (a split link: where the shared one
        was), moving as it moved."""
        for key, body in self.bodies.items():
            (pos, orn), (lin, ang), joints = saved[self._parent_key(key, saved)]
            pb.resetBasePositionAndOrientation(body, pos, orn, physicsClientId=self.c)
            pb.resetBaseVelocity(body, lin, ang, physicsClientId=self.c)
            for j, (q, v) in enumerate(joints):
                pb.resetJointState(body, j, q, v, physicsClientId=self.c)

    def step(self, steps: int = 1) -> None:
        for _ in range(steps):
            pb.stepSimulation(physicsClientId=self.c)
        self.t += steps * self.p.dt

    # ---- reading ------------------------------------------------------------------------
    def node_xy(self) -> np.ndarray:
        """(nodes, 2) positions of every node, in ``node_keys`` order."""
        out = np.empty((len(self.node_keys), 2))
        for i, n in enumerate(self.node_keys):
            body, link = self.node_at[n]
            out[i] = pb.getLinkState(body, link, physicsClientId=self.c)[4][:2]
        return out

    def module_outlines(self, node_xy: np.ndarray | None = None) -> np.ndarray:
        """(N, 4, 2) corners of each module: SW, SE, NE, NW."""
        xy = self.node_xy() if node_xy is None else node_xy
        return xy[self.module_nodes]

    def module_poses(self, node_xy: np.ndarray | None = None) -> np.ndarray:
        """(N, 3) centre x, y and yaw of each module (yaw from its south and north links)."""
        q = self.module_outlines(node_xy)
        centre = q.mean(axis=1)
        along = (q[:, 1] - q[:, 0]) + (q[:, 2] - q[:, 3])
        yaw = np.arctan2(along[:, 1], along[:, 0])
        return np.column_stack([centre, yaw])

    def faces(self, node_xy: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Face centres and outward unit normals (N, 4, 2), faces in slot order E, W, N, S,
        in module units (side = 1) so the light field of :mod:`module_node.sensing` applies."""
        q = self.module_outlines(node_xy) / self.p.side
        sw, se, ne, nw = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
        centres = np.stack([(se + ne) / 2, (sw + nw) / 2, (nw + ne) / 2, (sw + se) / 2], axis=1)
        middle = q.mean(axis=1)[:, None, :]
        normals = centres - middle
        normals /= np.maximum(np.linalg.norm(normals, axis=-1, keepdims=True), 1e-12)
        return centres, normals

    def centroid(self, node_xy: np.ndarray | None = None) -> np.ndarray:
        """The robot's centroid: the mean of its module centres (metres)."""
        return self.module_poses(node_xy)[:, :2].mean(axis=0)

    def state_vector(self) -> np.ndarray:
        """Every body pose and actuator position (for determinism checks)."""
        out = []
        for key in self.link_keys:
            pos, orn = pb.getBasePositionAndOrientation(self.bodies[key], physicsClientId=self.c)
            out += [*pos, *orn]
            out += [s[0] for s in pb.getJointStates(self.bodies[key], [0, 1, 2, 3], physicsClientId=self.c)]
        return np.array(out)


def connect(gui: bool = False) -> int:
    """A new PyBullet client: DIRECT unless ``gui`` (which needs a display)."""
    return pb.connect(pb.GUI if gui else pb.DIRECT)


def disconnect(client: int) -> None:
    pb.disconnect(physicsClientId=client)
