"""Writers of small LAS/LAZ and E57 files from known clouds, for the LiDAR reader tests, the
fuzzer's seeds and bench/lidar_bench.py (laspy and pye57's libE57, as real exporters use
them)."""

from __future__ import annotations

import struct
import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np

#: a UTM-sized frame (zone 33N-like easting/northing), millimetre steps
UTM_OFFSETS = (512345.678, 4123456.789, 100.0)
UTM_SCALES = (0.001, 0.001, 0.001)


def write_las(path, ints: np.ndarray, *, version="1.2", point_format=0, scales=UTM_SCALES,
              offsets=UTM_OFFSETS, rgb=None, intensity=None, classification=None,
              normals=None, normal_names=("NormalX", "NormalY", "NormalZ")):
    """A LAS (or, by its suffix, LAZ) file of the (N, 3) integer coordinates ``ints``: the
    points are ``ints * scales + offsets``. ``normals`` go into float32 extra bytes."""
    import laspy

    header = laspy.LasHeader(point_format=point_format, version=version)
    header.scales = np.asarray(scales, dtype=np.float64)
    header.offsets = np.asarray(offsets, dtype=np.float64)
    if normals is not None:
        header.add_extra_dims([laspy.ExtraBytesParams(name=n, type=np.float32)
                               for n in normal_names])
    las = laspy.LasData(header)
    ints = np.asarray(ints)
    las.X, las.Y, las.Z = ints[:, 0], ints[:, 1], ints[:, 2]
    n = len(ints)
    if rgb is not None:
        las.red, las.green, las.blue = (np.asarray(rgb[:, i], dtype=np.uint16) for i in range(3))
    if intensity is not None:
        las.intensity = np.asarray(intensity, dtype=np.uint16)
    if classification is not None:
        las.classification = np.asarray(classification, dtype=np.uint8)
    if normals is not None:
        for i, name in enumerate(normal_names):
            las[name] = np.asarray(normals[:, i], dtype=np.float32)
    assert len(las.points) == n
    las.write(str(path))
    return path


NOR_URI = "http://www.libe57.org/E57_NOR_surface_normals.txt"


def write_e57(path, scans: list[dict]):
    """An E57 file of ``scans``, each a dict: ``xyz`` (N, 3) local coordinates (written as
    doubles) or ``rae`` (N, 3) range/azimuth/elevation; optional ``rotation`` (w, x, y, z),
    ``translation``, ``rgb`` (N, 3) integers with ``color_limits`` (lo, hi) and
    ``color_field`` (the prototype's (lo, hi), default the limits), ``intensity``,
    ``normals`` (``nor:`` extension), ``invalid`` (N,) states."""
    from pye57 import libe57 as lib

    def guid(part: str) -> str:  # the same file for the same name, so a seeded fuzz repeats
        return f"{{{uuid.uuid5(uuid.NAMESPACE_URL, f'{Path(path).name}/{part}')}}}"

    imf = lib.ImageFile(str(path), "w")
    imf.extensionsAdd("", lib.E57_V1_0_URI)
    imf.extensionsAdd("nor", NOR_URI)
    root = imf.root()
    root.set("formatName", lib.StringNode(imf, "ASTM E57 3D Imaging Data File"))
    root.set("guid", lib.StringNode(imf, guid("file")))
    root.set("versionMajor", lib.IntegerNode(imf, 1))
    root.set("versionMinor", lib.IntegerNode(imf, 0))
    root.set("coordinateMetadata", lib.StringNode(imf, ""))
    root.set("data3D", lib.VectorNode(imf, True))
    root.set("images2D", lib.VectorNode(imf, True))
    data3d = lib.VectorNode(root.get("data3D"))
    for index, scan in enumerate(scans):
        node = lib.StructureNode(imf)
        node.set("guid", lib.StringNode(imf, guid(f"scan {index}")))
        node.set("name", lib.StringNode(imf, f"scan {index}"))
        if "rotation" in scan or "translation" in scan:
            pose = lib.StructureNode(imf)
            node.set("pose", pose)
            rot = lib.StructureNode(imf)
            for k, v in zip("wxyz", scan.get("rotation", (1.0, 0.0, 0.0, 0.0)), strict=True):
                rot.set(k, lib.FloatNode(imf, float(v)))
            pose.set("rotation", rot)
            tr = lib.StructureNode(imf)
            for k, v in zip("xyz", scan.get("translation", (0.0, 0.0, 0.0)), strict=True):
                tr.set(k, lib.FloatNode(imf, float(v)))
            pose.set("translation", tr)
        proto = lib.StructureNode(imf)
        columns = {}
        if "xyz" in scan:
            names = ("cartesianX", "cartesianY", "cartesianZ")
            values = np.asarray(scan["xyz"], dtype=np.float64)
        else:
            names = ("sphericalRange", "sphericalAzimuth", "sphericalElevation")
            values = np.asarray(scan["rae"], dtype=np.float64)
        for i, name in enumerate(names):
            proto.set(name, lib.FloatNode(imf, 0.0, lib.FloatPrecision.E57_DOUBLE))
            columns[name] = np.ascontiguousarray(values[:, i])
        n = len(values)
        if "invalid" in scan:
            state = "cartesianInvalidState" if "xyz" in scan else "sphericalInvalidState"
            proto.set(state, lib.IntegerNode(imf, 0, 0, 2))
            columns[state] = np.asarray(scan["invalid"], dtype=np.int8)
        if "rgb" in scan:
            lo, hi = scan.get("color_limits", (0, 255))
            flo, fhi = scan.get("color_field", (lo, hi))
            box = lib.StructureNode(imf)
            for i, channel in enumerate(("Red", "Green", "Blue")):
                proto.set(f"color{channel}", lib.IntegerNode(imf, int(flo), int(flo), int(fhi)))
                # uint16, not int64: the binding reads a numpy int64 ('l') as 32-bit
                columns[f"color{channel}"] = np.ascontiguousarray(scan["rgb"][:, i],
                                                                  dtype=np.uint16)
                box.set(f"color{channel}Minimum", lib.IntegerNode(imf, int(lo)))
                box.set(f"color{channel}Maximum", lib.IntegerNode(imf, int(hi)))
            node.set("colorLimits", box)
        if "intensity" in scan:
            proto.set("intensity", lib.FloatNode(imf, 0.0, lib.FloatPrecision.E57_SINGLE))
            columns["intensity"] = np.asarray(scan["intensity"], dtype=np.float32)
        if "normals" in scan:
            for i, name in enumerate(("nor:normalX", "nor:normalY", "nor:normalZ")):
                proto.set(name, lib.FloatNode(imf, 0.0, lib.FloatPrecision.E57_SINGLE))
                columns[name] = np.ascontiguousarray(scan["normals"][:, i], dtype=np.float32)
        points = lib.CompressedVectorNode(imf, proto, lib.VectorNode(imf, True))
        node.set("points", points)
        data3d.append(node)
        if n:
            buffers = lib.VectorSourceDestBuffer()
            for name, column in columns.items():
                buffers.append(lib.SourceDestBuffer(imf, name, column, n, True, True))
            writer = points.writer(buffers)
            writer.write(n)
            writer.close()
    imf.close()
    return path


# ---- editing an E57 file inside its checksummed pages

E57_PAGE, E57_PAYLOAD = 1024, 1020
_CRC32C = []
for _byte in range(256):
    for _ in range(8):
        _byte = (_byte >> 1) ^ 0x82F63B78 if _byte & 1 else _byte >> 1
    _CRC32C.append(_byte)


def _crc32c(data: bytes) -> int:
    crc = 0xFFFFFFFF
    for byte in data:
        crc = _CRC32C[(crc ^ byte) & 0xFF] ^ (crc >> 8)
    return crc ^ 0xFFFFFFFF


@dataclass
class E57Pages:
    """An E57 file's logical bytes (each 1024-byte page less its CRC-32C), split into the
    binary sections (``body``, after the 48-byte header) and the XML section, so a test can
    edit either and page the file again (``bytes()``: fresh checksums, the header's lengths
    updated). libE57 refuses a page whose checksum fails, so an edit must be made this way to
    reach its XML parser or its point decoder."""

    logical: bytearray
    xml_at: int
    xml_length: int

    @classmethod
    def of(cls, data: bytes) -> E57Pages | None:
        """The pages of ``data``, or None where it has no E57 header and XML section."""
        logical = bytearray(b"".join(data[i:i + E57_PAYLOAD]
                                     for i in range(0, len(data), E57_PAGE)))
        if len(logical) < 48:
            return None
        xml_physical, xml_length = struct.unpack_from("<QQ", logical, 24)
        xml_at = xml_physical - 4 * (xml_physical // E57_PAGE)
        if not 48 <= xml_at <= xml_at + xml_length <= len(logical):
            return None
        return cls(logical, xml_at, xml_length)

    @property
    def xml(self) -> bytes:
        return bytes(self.logical[self.xml_at:self.xml_at + self.xml_length])

    @xml.setter
    def xml(self, text: bytes) -> None:
        self.logical[self.xml_at:self.xml_at + self.xml_length] = text
        self.xml_length = len(text)
        struct.pack_into("<Q", self.logical, 32, len(text))

    @property
    def body(self) -> bytes:
        return bytes(self.logical[48:self.xml_at])

    @body.setter
    def body(self, data: bytes) -> None:
        """The binary sections, cut or padded with zeros to their length (the XML's offsets
        into them stay right)."""
        size = self.xml_at - 48
        self.logical[48:self.xml_at] = data[:size] + bytes(size - len(data[:size]))

    def bytes(self) -> bytes:
        logical = self.logical + bytes(-len(self.logical) % E57_PAYLOAD)
        pages = len(logical) // E57_PAYLOAD
        struct.pack_into("<Q", logical, 16, pages * E57_PAGE)
        out = bytearray()
        for i in range(pages):
            page = bytes(logical[i * E57_PAYLOAD:(i + 1) * E57_PAYLOAD])
            out += page + struct.pack(">I", _crc32c(page))
        return bytes(out)
