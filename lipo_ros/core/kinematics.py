"""
Forward kinematics and the positional Jacobian of a serial chain read from a URDF.

Only what the task-space bound needs: the chain from a base link to a tip link, made of
revolute, continuous, prismatic and fixed joints (origin xyz/rpy, axis), evaluated for many
configurations at once with numpy. The URDF is parsed with the standard library's XML parser:
a serial chain needs joints, origins, axes and limits, which is not worth a dependency.
"""

from dataclasses import dataclass
import math
from typing import Dict, List, Optional, Sequence, Tuple
import xml.etree.ElementTree as ElementTree

import numpy as np

REVOLUTE, CONTINUOUS, PRISMATIC, FIXED = 'revolute', 'continuous', 'prismatic', 'fixed'
MOVABLE_TYPES = (REVOLUTE, CONTINUOUS, PRISMATIC)


class KinematicsError(ValueError):
    """The URDF or the requested chain cannot be used (the message says which part and why)."""


@dataclass(frozen=True)
class UrdfJoint:
    """One URDF joint: where it sits on its parent link and how it moves."""

    name: str
    joint_type: str
    parent: str
    child: str
    origin: np.ndarray            # 4x4 transform parent link -> joint frame at q = 0
    axis: np.ndarray              # unit axis in the joint frame
    lower: Optional[float] = None
    upper: Optional[float] = None
    mimic: Optional[str] = None


def _floats(text: Optional[str], count: int, what: str) -> np.ndarray:
    if text is None:
        return np.zeros(count)
    try:
        values = [float(v) for v in text.split()]
    except ValueError:
        raise KinematicsError(f'{what}: {text!r} is not {count} numbers') from None
    if len(values) != count or not all(math.isfinite(v) for v in values):
        raise KinematicsError(f'{what}: {text!r} is not {count} finite numbers')
    return np.array(values)


def rpy_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Return the URDF rotation for fixed-axis roll, pitch, yaw: Rz(yaw) Ry(pitch) Rx(roll)."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    return np.array([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr]])


def _parse_joint(element) -> UrdfJoint:
    name = element.get('name')
    joint_type = element.get('type')
    if not name or not joint_type:
        raise KinematicsError('URDF joint without a name or type attribute')
    parent, child = element.find('parent'), element.find('child')
    if parent is None or child is None or not parent.get('link') or not child.get('link'):
        raise KinematicsError(f'joint {name!r}: needs <parent link=...> and <child link=...>')
    origin = np.eye(4)
    origin_element = element.find('origin')
    if origin_element is not None:
        origin[:3, 3] = _floats(origin_element.get('xyz'), 3, f'joint {name!r} origin xyz')
        origin[:3, :3] = rpy_matrix(*_floats(origin_element.get('rpy'), 3,
                                             f'joint {name!r} origin rpy'))
    axis_element = element.find('axis')
    axis = (np.array([1.0, 0.0, 0.0]) if axis_element is None
            else _floats(axis_element.get('xyz'), 3, f'joint {name!r} axis'))
    lower = upper = None
    limit = element.find('limit')
    if limit is not None and joint_type in (REVOLUTE, PRISMATIC):
        lower = float(_floats(limit.get('lower', '0'), 1, f'joint {name!r} limit lower')[0])
        upper = float(_floats(limit.get('upper', '0'), 1, f'joint {name!r} limit upper')[0])
    mimic = element.find('mimic')
    if joint_type in MOVABLE_TYPES:
        norm = float(np.linalg.norm(axis))
        if norm < 1e-9:
            raise KinematicsError(f'joint {name!r}: axis is zero')
        axis = axis / norm
    return UrdfJoint(name=name, joint_type=joint_type, parent=parent.get('link'),
                     child=child.get('link'), origin=origin, axis=axis, lower=lower,
                     upper=upper, mimic=None if mimic is None else mimic.get('joint'))


def joint_tree(urdf_xml: str) -> Tuple[Dict[str, ElementTree.Element], Tuple[str, ...]]:
    """
    Return (<joint> elements by child link, link names) of a URDF document.

    Only the tree structure is checked here; a joint's origin, axis and limits are parsed
    when it lies on the requested chain, so a flaw elsewhere in a big robot description
    (another arm, a sensor mount) does not disable the bound.
    """
    try:
        root = ElementTree.fromstring(urdf_xml)
    except ElementTree.ParseError as error:
        raise KinematicsError(f'robot description is not valid XML: {error}') from None
    if root.tag != 'robot':
        raise KinematicsError(f'robot description: top element is <{root.tag}>, not <robot>')
    links = tuple(link.get('name') for link in root.findall('link'))
    by_child: Dict[str, ElementTree.Element] = {}
    names = set()
    for element in root.findall('joint'):
        name, child = element.get('name'), element.find('child')
        if not name or child is None or not child.get('link'):
            raise KinematicsError(f'URDF joint {name!r}: needs a name and <child link=...>')
        if name in names:
            raise KinematicsError(f'URDF joint name {name!r} is used twice')
        names.add(name)
        link = child.get('link')
        if link in by_child:
            raise KinematicsError(f'URDF link {link!r} has two parent joints '
                                  f'({by_child[link].get("name")!r} and {name!r})')
        by_child[link] = element
    return by_child, links


def _rotations(axis: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """Return rotations about a unit axis by each angle (Rodrigues), shape (N, 3, 3)."""
    x, y, z = axis
    skew = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    sin, cos = np.sin(angles)[:, None, None], np.cos(angles)[:, None, None]
    return np.eye(3) + sin * skew + (1.0 - cos) * (skew @ skew)


class SerialChain:
    """
    The movable joints from ``base_link`` to ``tip_link`` of a URDF, base first.

    ``forward`` gives the tip position in the base frame; ``jacobian`` its derivative with
    respect to the chain's joint positions (metres per radian, or per metre for prismatic).
    """

    def __init__(self, urdf_xml: str, base_link: str, tip_link: str):
        by_child, links = joint_tree(urdf_xml)
        for role, link in (('base link', base_link), ('tip link', tip_link)):
            if link not in links:
                raise KinematicsError(f'{role} {link!r} is not a link of the URDF '
                                      f'(links: {", ".join(links)})')
        path: List[UrdfJoint] = []
        link = tip_link
        while link != base_link:
            element = by_child.get(link)
            if element is None:
                raise KinematicsError(f'base link {base_link!r} is not an ancestor of tip link '
                                      f'{tip_link!r}: the chain from the tip ends at {link!r}')
            joint = _parse_joint(element)
            if joint.joint_type not in MOVABLE_TYPES + (FIXED,):
                raise KinematicsError(f'joint {joint.name!r} of the chain has type '
                                      f'{joint.joint_type!r}; only revolute, continuous, '
                                      'prismatic and fixed joints are supported')
            if joint.mimic and joint.joint_type in MOVABLE_TYPES:
                raise KinematicsError(f'joint {joint.name!r} of the chain mimics '
                                      f'{joint.mimic!r}; mimic joints in the chain are not '
                                      'supported')
            path.append(joint)
            link = joint.parent
            if len(path) > len(links):
                raise KinematicsError('the URDF joint tree has a cycle')
        path.reverse()
        self.base_link, self.tip_link = base_link, tip_link
        # Consecutive fixed transforms are folded into the next joint's origin; the last
        # element's motion is None (the fixed offset to the tip).
        self._elements: List[Tuple[np.ndarray, Optional[UrdfJoint]]] = []
        pending = np.eye(4)
        for joint in path:
            pending = pending @ joint.origin
            if joint.joint_type in MOVABLE_TYPES:
                self._elements.append((pending, joint))
                pending = np.eye(4)
        self._tip_offset = pending
        self.joints: Tuple[UrdfJoint, ...] = tuple(j for _, j in self._elements)
        self.joint_names: Tuple[str, ...] = tuple(j.name for j in self.joints)
        if not self.joints:
            raise KinematicsError(f'the chain {base_link!r} -> {tip_link!r} has no movable '
                                  'joint')
        self.prismatic = np.array([j.joint_type == PRISMATIC for j in self.joints])

    @property
    def num_joints(self) -> int:
        """Return the number of movable joints in the chain."""
        return len(self.joints)

    def urdf_limits(self) -> Tuple[np.ndarray, np.ndarray]:
        """Return (lower, upper) from the URDF; continuous joints get [-pi, pi]."""
        lower, upper = [], []
        for joint in self.joints:
            if joint.lower is None:
                if joint.joint_type == PRISMATIC:
                    raise KinematicsError(f'prismatic joint {joint.name!r} has no <limit>: give '
                                          'position limits in the parameters instead')
                # Continuous (or a revolute joint without the <limit> the spec requires): a
                # full turn covers every posture.
                lower.append(-math.pi)
                upper.append(math.pi)
            elif joint.lower > joint.upper:
                raise KinematicsError(f'joint {joint.name!r}: limit lower {joint.lower} > upper '
                                      f'{joint.upper}')
            else:
                lower.append(joint.lower)
                upper.append(joint.upper)
        return np.array(lower), np.array(upper)

    def _walk(self, q: np.ndarray):
        """Return tip positions (N, 3), joint axes (N, n, 3) and joint origins (N, n, 3)."""
        count = q.shape[0]
        rotation = np.broadcast_to(np.eye(3), (count, 3, 3))
        position = np.zeros((count, 3))
        axes = np.empty((count, self.num_joints, 3))
        origins = np.empty((count, self.num_joints, 3))
        for index, (offset, joint) in enumerate(self._elements):
            position = position + rotation @ offset[:3, 3]
            rotation = rotation @ offset[:3, :3]
            axes[:, index] = rotation @ joint.axis
            origins[:, index] = position
            if joint.joint_type == PRISMATIC:
                position = position + q[:, index, None] * axes[:, index]
            else:
                rotation = rotation @ _rotations(joint.axis, q[:, index])
        tip = position + rotation @ self._tip_offset[:3, 3]
        return tip, axes, origins

    def _as_batch(self, q) -> Tuple[np.ndarray, Tuple[int, ...]]:
        q = np.asarray(q, dtype=float)
        if q.shape[-1:] != (self.num_joints,):
            raise KinematicsError(f'joint positions: last axis must have {self.num_joints} '
                                  f'entries ({", ".join(self.joint_names)}), got shape {q.shape}')
        return q.reshape(-1, self.num_joints), q.shape[:-1]

    def forward(self, q) -> np.ndarray:
        """Return the tip position(s) in the base frame, shape (..., 3), metres."""
        batch, shape = self._as_batch(q)
        return self._walk(batch)[0].reshape(shape + (3,))

    def forward_and_jacobian(self, q) -> Tuple[np.ndarray, np.ndarray]:
        """Return tip positions (..., 3) and positional Jacobians (..., 3, n)."""
        batch, shape = self._as_batch(q)
        tip, axes, origins = self._walk(batch)
        columns = np.where(self.prismatic[None, :, None], axes,
                           np.cross(axes, tip[:, None, :] - origins))
        return (tip.reshape(shape + (3,)),
                np.swapaxes(columns, 1, 2).reshape(shape + (3, self.num_joints)))

    def jacobian(self, q) -> np.ndarray:
        """Return the positional Jacobian(s), shape (..., 3, n)."""
        return self.forward_and_jacobian(q)[1]


def chain_columns(chain_joints: Sequence[str], configured_joints: Sequence[str]) -> np.ndarray:
    """Return, per chain joint, its column in the configured joint order (clear error if not)."""
    missing = [name for name in chain_joints if name not in configured_joints]
    if missing:
        raise KinematicsError(f'joints {missing} of the kinematic chain are not in joint_names '
                              f'{list(configured_joints)}: their positions are unknown')
    return np.array([list(configured_joints).index(name) for name in chain_joints], dtype=int)


@dataclass(frozen=True)
class JointLimits:
    """Per-joint limits read from a URDF, NaN where it gives none (see urdf_joint_limits)."""

    lower_rad: np.ndarray
    upper_rad: np.ndarray
    velocity_rad_s: np.ndarray


def urdf_joint_limits(urdf_xml: str, joint_names: Sequence[str]) -> JointLimits:
    """
    Return the position and velocity limits the URDF gives for each of ``joint_names``.

    A joint missing from the URDF, a continuous joint (no position limits), or a <limit>
    without a velocity attribute gets NaN there. Raises KinematicsError for a malformed
    description or a joint whose lower limit exceeds its upper one (or velocity is not > 0).
    """
    by_child, _ = joint_tree(urdf_xml)
    by_name = {element.get('name'): element for element in by_child.values()}
    lower, upper, velocity = (np.full(len(joint_names), np.nan) for _ in range(3))
    for index, name in enumerate(joint_names):
        element = by_name.get(name)
        if element is None:
            continue
        joint = _parse_joint(element)
        if joint.lower is not None:
            if not joint.lower < joint.upper:
                raise KinematicsError(f'joint {name!r}: limit lower {joint.lower} is not < '
                                      f'upper {joint.upper}')
            lower[index], upper[index] = joint.lower, joint.upper
        limit = element.find('limit')
        if limit is not None and limit.get('velocity') is not None and (
                joint.joint_type in MOVABLE_TYPES):
            value = float(_floats(limit.get('velocity'), 1, f'joint {name!r} limit velocity')[0])
            if value <= 0:
                raise KinematicsError(f'joint {name!r}: limit velocity {value} is not > 0')
            velocity[index] = value
    return JointLimits(lower, upper, velocity)


__all__ = ['chain_columns', 'joint_tree', 'JointLimits', 'KinematicsError', 'rpy_matrix',
           'SerialChain', 'UrdfJoint', 'urdf_joint_limits']
