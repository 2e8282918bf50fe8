"""What the ``scene.xml`` writers of Mitsuba 3 (:mod:`.mitsuba3`) and Mitsuba 0.6
(:mod:`.mitsuba06`) share: numbers as attributes, a box's transform and the light."""
from __future__ import annotations

import xml.etree.ElementTree as ET

import numpy as np

from ..types.camera import Light


def xml_num(x: float) -> str:
    """A number as an XML attribute (the shortest repr that reads back as the same double)."""
    return repr(float(x))


def xml_vec(v) -> str:
    """A vector as an XML attribute, ``"x, y, z"``."""
    return ", ".join(xml_num(x) for x in v)


def box_transform(parent: ET.Element, name: str, lo: np.ndarray, hi: np.ndarray, unit_cube: bool) -> None:
    """A transform ``name`` mapping [0, 1]^3 (``unit_cube=False``) or [-1, 1]^3 onto the box [lo, hi]
    (world units)."""
    t = ET.SubElement(parent, "transform", name=name)
    if unit_cube:
        s, c = (hi - lo) / 2, (hi + lo) / 2
    else:
        s, c = hi - lo, lo
    ET.SubElement(t, "scale", x=xml_num(s[0]), y=xml_num(s[1]), z=xml_num(s[2]))
    ET.SubElement(t, "translate", x=xml_num(c[0]), y=xml_num(c[1]), z=xml_num(c[2]))


def light_elements(parent: ET.Element, light: Light) -> None:
    """A ``directional`` emitter (``direction`` = direction of travel) and, for ambient > 0, a ``constant`` one."""
    col = np.asarray(light.color) * light.intensity
    e = ET.SubElement(parent, "emitter", type="directional")
    ET.SubElement(e, "vector", name="direction", x=xml_num(light.direction[0]), y=xml_num(light.direction[1]),
                  z=xml_num(light.direction[2]))
    ET.SubElement(e, "rgb", name="irradiance", value=xml_vec(col))
    if light.ambient > 0:
        c = ET.SubElement(parent, "emitter", type="constant")
        ET.SubElement(c, "rgb", name="radiance", value=xml_vec(col * light.ambient))
