"""WIP (issue 5): building the modified "My Way Home" maps of thesis ch. 3 from the stock WAD.

This section will move into ppo_hetero_centralized.py once the rest of the script exists.
"""

import os
import re
import struct

import vizdoom

STOCK_WAD = os.path.join(os.path.dirname(vizdoom.__file__), "scenarios", "my_way_home.wad")
STAND_CEILING, LOW_CEILING = 128, 40  # standing needs >= 56 units of headroom, crouched >= 28
# Spawn settings: (first map spot tid, number of spots) that the ENTER script draws from.
SPAWNS = {"dense": (10, 17), "sparse": (10, 1), "very-sparse": (15, 1)}
# Corridors as boxes (x0, x1, y0, y1, kind) laid end to end; kind "open" has the rooms'
# height, "low" a ceiling only a crouching agent passes, "door" a door that opens with USE.
CORRIDORS = {
    # middle-right room -> right room, far apart on the normal route
    1: [(768, 832, -208, -144, "open"), (832, 896, -208, -144, "low"), (896, 960, -208, -144, "open")],
    # bottom room's east wall -> under the goal alcove, up through its south wall
    2: [(544, 736, -480, -416, "open"), (736, 800, -480, -416, "low"), (800, 1056, -480, -416, "open")],
    3: [(768, 856, -208, -144, "open"), (856, 872, -208, -144, "door"), (872, 960, -208, -144, "open")],
}


def read_wad(path):
    """The lumps of a WAD as a list of (name, bytes), in directory order."""
    data = open(path, "rb").read()
    count, offset = struct.unpack_from("<4xii", data)
    lumps = []
    for i in range(count):
        pos, size, name = struct.unpack_from("<ii8s", data, offset + 16 * i)
        lumps.append((name.rstrip(b"\0").decode(), data[pos:pos + size]))
    return lumps


def write_wad(path, lumps):
    body, directory, pos = b"", b"", 12
    for name, data in lumps:
        directory += struct.pack("<ii8s", pos, len(data), name.encode())
        body += data
        pos += len(data)
    with open(path, "wb") as f:
        f.write(struct.pack("<4sii", b"PWAD", len(lumps), pos) + body + directory)


class UdmfMap:
    """A UDMF TEXTMAP as lists of blocks; each block a dict of the raw value strings."""

    KINDS = ("thing", "vertex", "linedef", "sidedef", "sector")

    def __init__(self, text):
        self.namespace = re.search(r'namespace\s*=\s*"(\w+)"', text).group(1)
        self.blocks = {kind: [] for kind in self.KINDS}
        for kind, body in re.findall(r"(\w+)\s*(?://[^\n]*)?\s*\{([^}]*)\}", text):
            self.blocks[kind].append(dict(re.findall(r"(\w+)\s*=\s*([^;]+?)\s*;", body)))
        self.vertices, self.lines = self.blocks["vertex"], self.blocks["linedef"]
        self.sides, self.sectors = self.blocks["sidedef"], self.blocks["sector"]

    def text(self):
        out = [f'namespace = "{self.namespace}";']
        for kind in self.KINDS:
            for i, block in enumerate(self.blocks[kind]):
                out.append(f"{kind} // {i}\n{{\n" + "".join(f"{k} = {v};\n" for k, v in block.items()) + "}\n")
        return "\n".join(out) + "\n"

    def xy(self, v):
        return float(self.vertices[v]["x"]), float(self.vertices[v]["y"])

    def vertex(self, x, y):
        for i in range(len(self.vertices)):
            if self.xy(i) == (x, y):
                return i
        self.vertices.append({"x": f"{x:.3f}", "y": f"{y:.3f}"})
        return len(self.vertices) - 1

    def side(self, sector, **textures):
        self.sides.append({"sector": str(sector), **{k: f'"{v}"' for k, v in textures.items()}})
        return len(self.sides) - 1

    def split(self, line, x, y):
        """Split a linedef at (x, y), which lies inside it; the second half gets copies of its sides."""
        new = dict(self.lines[line])
        new["v1"] = self.lines[line]["v2"] = str(self.vertex(x, y))
        for key in ("sidefront", "sideback"):
            if key in new:
                self.sides.append(dict(self.sides[int(new[key])]))
                new[key] = str(len(self.sides) - 1)
        self.lines.append(new)
        return len(self.lines) - 1


def _on_segment(p, a, b):
    """Parameter t of p on the axis-aligned segment a->b, or None when p is off it."""
    if a[0] == b[0] == p[0] and min(a[1], b[1]) <= p[1] <= max(a[1], b[1]):
        return (p[1] - a[1]) / (b[1] - a[1])
    if a[1] == b[1] == p[1] and min(a[0], b[0]) <= p[0] <= max(a[0], b[0]):
        return (p[0] - a[0]) / (b[0] - a[0])
    return None


def add_corridor(m, boxes, wall="STARTAN2", door="BIGDOOR2"):
    """Carve axis-aligned boxes (one sector each) into the void. A box edge that lies on a room's
    one-sided wall becomes a two-sided line into that room; edges shared by two boxes become
    two-sided lines between them; the rest become one-sided walls. Returns the boxes' sectors."""
    first_sector = len(m.sectors)
    for x0, x1, y0, y1, kind in boxes:
        ceiling = {"open": STAND_CEILING, "low": LOW_CEILING, "door": 0}[kind]
        sector = {**m.sectors[0], "heightceiling": str(ceiling)}
        if kind == "door":
            sector["id"] = "1"
        m.sectors.append(sector)
    done = set()
    for b, (x0, x1, y0, y1, kind) in enumerate(boxes):
        sector = first_sector + b
        # counter-clockwise corners: walking each edge, the box is on the left, so the
        # corridor's side is the back of a line drawn in this direction, the front of the reverse
        corners = [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]
        for k in range(4):
            a, c = corners[k], corners[(k + 1) % 4]
            cuts = {0.0, 1.0}
            for other, (u0, u1, w0, w1, _) in enumerate(boxes):
                for p in ((u0, w0), (u1, w0), (u1, w1), (u0, w1)):
                    t = _on_segment(p, a, c)
                    if t is not None and other != b:
                        cuts.add(t)
            for li, line in enumerate(m.lines):
                if "sideback" in line:
                    continue
                for p in (m.xy(int(line["v1"])), m.xy(int(line["v2"]))):
                    t = _on_segment(p, a, c)
                    if t is not None:
                        cuts.add(t)
            cuts = sorted(cuts)
            for t0, t1 in zip(cuts, cuts[1:]):
                p = (a[0] + t0 * (c[0] - a[0]), a[1] + t0 * (c[1] - a[1]))
                q = (a[0] + t1 * (c[0] - a[0]), a[1] + t1 * (c[1] - a[1]))
                key = frozenset((p, q))
                if key in done:
                    continue
                done.add(key)
                _place_segment(m, p, q, sector, boxes, first_sector, kind, wall, door)
    return list(range(first_sector, len(m.sectors)))


def _ends(m, line):
    return m.xy(int(m.lines[line]["v1"])), m.xy(int(m.lines[line]["v2"]))


def _place_segment(m, p, q, sector, boxes, first_sector, kind, wall, door):
    """One piece p->q of a box edge (box on its left): a portal into a room, into the
    neighbouring box, or a new wall."""
    mid = ((p[0] + q[0]) / 2, (p[1] + q[1]) / 2)
    # a room's one-sided wall under this piece: split it down to the piece and open it
    for li in range(len(m.lines)):
        if "sideback" in m.lines[li] or _on_segment(mid, *_ends(m, li)) is None:
            continue
        for point in (p, q):
            t = _on_segment(point, *_ends(m, li))
            if 0 < t < 1:
                right = m.split(li, *point)
                if _on_segment(mid, *_ends(m, right)) is not None:
                    li = right
        line = m.lines[li]
        line.pop("blocking", None)
        line["twosided"] = "true"
        room_side = m.sides[int(line["sidefront"])]
        room_side["texturetop"] = room_side.pop("texturemiddle", f'"{wall}"')
        line["sideback"] = str(m.side(sector, texturetop=wall))
        return
    # the neighbouring box on the other side of this piece: one two-sided line, drawn q->p so
    # that its front (right-hand) side is this box
    for other, (x0, x1, y0, y1, other_kind) in enumerate(boxes):
        if first_sector + other != sector and x0 <= mid[0] <= x1 and y0 <= mid[1] <= y1:
            front, back = m.side(sector, texturetop=wall), m.side(first_sector + other, texturetop=wall)
            line = {"v1": str(m.vertex(*q)), "v2": str(m.vertex(*p)), "twosided": "true",
                    "sidefront": str(front), "sideback": str(back)}
            if "door" in (kind, other_kind):
                # Door_Open (special 11) on the sector tagged 1, speed 64, usable from both sides;
                # the door's face is the upper texture seen from the open box
                line.update({"special": "11", "arg0": "1", "arg1": "64", "playeruse": "true",
                             "playeruseback": "true"})
                m.sides[back if kind == "door" else front]["texturetop"] = f'"{door}"'
            m.lines.append(line)
            return
    # nothing there: a wall facing into the box (its front, the right of q->p)
    m.lines.append({"v1": str(m.vertex(*q)), "v2": str(m.vertex(*p)), "blocking": "true",
                    "sidefront": str(m.side(sector, texturemiddle=wall))})


def patch_spawn(behavior, spawn):
    """Make the compiled ENTER script draw the start spot from SPAWNS[spawn]: its "MINI" chunk
    holds the map variables armour_x, armour_tid, map_point_start_id, map_points."""
    start, count = SPAWNS[spawn]
    i = behavior.find(b"MINI")
    assert i >= 0 and struct.unpack_from("<i", behavior, i + 20) == (10,), "unexpected BEHAVIOR lump"
    return behavior[:i + 20] + struct.pack("<ii", start, count) + behavior[i + 28:]


def build_wad(path, setup, spawn):
    lumps = dict(read_wad(STOCK_WAD))
    m = UdmfMap(lumps["TEXTMAP"].decode())
    add_corridor(m, CORRIDORS[setup])
    # ZNODES would no longer match the geometry (the engine then hangs); it rebuilds them itself
    write_wad(path, [("MAP01", b""), ("TEXTMAP", m.text().encode()),
                     ("BEHAVIOR", patch_spawn(lumps["BEHAVIOR"], spawn)), ("DIALOGUE", lumps["DIALOGUE"]),
                     ("SCRIPTS", lumps["SCRIPTS"]), ("ENDMAP", b"")])
    return m


def add_spot(m, x, y, tid):
    """A map spot (thing 9001) the ENTER script can move the player to; for tests."""
    m.blocks["thing"].append({"id": str(tid), "x": f"{x:.3f}", "y": f"{y:.3f}", "angle": "0", "type": "9001",
                              **{k: "true" for k in ("skill1", "skill2", "skill3", "skill4", "skill5", "single")}})
