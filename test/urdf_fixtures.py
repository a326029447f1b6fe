"""URDF documents for kinematics tests: a planar arm (closed-form kinematics), random chains."""

import numpy as np

PLANAR_LENGTHS_M = (0.4, 0.3, 0.2)


def _joint(name, joint_type, parent, child, xyz=(0, 0, 0), rpy=(0, 0, 0), axis=None,
           limits=None, extra=''):
    def numbers(values):
        return ' '.join(repr(float(v)) for v in values)

    axis_xml = '' if axis is None else f'<axis xyz="{numbers(axis)}"/>'
    limit_xml = ('' if limits is None else
                 f'<limit lower="{float(limits[0])!r}" upper="{float(limits[1])!r}" '
                 'effort="1" velocity="1"/>')
    return (f'<joint name="{name}" type="{joint_type}"><parent link="{parent}"/>'
            f'<child link="{child}"/><origin xyz="{numbers(xyz)}" rpy="{numbers(rpy)}"/>'
            f'{axis_xml}{limit_xml}{extra}</joint>')


def _robot(links, joints):
    return ('<?xml version="1.0"?><robot name="test">'
            + ''.join(f'<link name="{name}"/>' for name in links) + ''.join(joints)
            + '</robot>')


def planar_arm_urdf(lengths=PLANAR_LENGTHS_M):
    """
    Three revolute joints about z, links along x, plus a tool link and a gripper finger.

    The tip ('tool') is ``lengths[2]`` beyond joint 3; a fixed joint mounts the arm on 'world'
    and a prismatic finger hangs off the last link (not on the world -> tool chain).
    """
    l1, l2, l3 = lengths
    links = ['world', 'base', 'link1', 'link2', 'link3', 'tool', 'finger']
    joints = [
        _joint('mount', 'fixed', 'world', 'base'),
        _joint('j1', 'revolute', 'base', 'link1', axis=(0, 0, 1), limits=(-2.5, 2.5)),
        _joint('j2', 'revolute', 'link1', 'link2', xyz=(l1, 0, 0), axis=(0, 0, 1),
               limits=(-2.5, 2.5)),
        _joint('j3', 'continuous', 'link2', 'link3', xyz=(l2, 0, 0), axis=(0, 0, 1)),
        _joint('tool_joint', 'fixed', 'link3', 'tool', xyz=(l3, 0, 0)),
        _joint('finger_joint', 'prismatic', 'link3', 'finger', axis=(0, 1, 0),
               limits=(0.0, 0.04)),
    ]
    return _robot(links, joints)


def planar_forward(q, lengths=PLANAR_LENGTHS_M):
    """Closed-form tip position (x, y, 0) of the planar arm."""
    q = np.asarray(q, dtype=float)
    phi = np.cumsum(q, axis=-1)
    lengths = np.asarray(lengths)
    return np.stack([np.sum(lengths * np.cos(phi), axis=-1),
                     np.sum(lengths * np.sin(phi), axis=-1), np.zeros(q.shape[:-1])], axis=-1)


def planar_jacobian(q, lengths=PLANAR_LENGTHS_M):
    """Closed-form positional Jacobian (3 x 3) of the planar arm."""
    q = np.asarray(q, dtype=float)
    phi = np.cumsum(q)
    lengths = np.asarray(lengths)
    jacobian = np.zeros((3, 3))
    for i in range(3):
        jacobian[0, i] = -np.sum(lengths[i:] * np.sin(phi[i:]))
        jacobian[1, i] = np.sum(lengths[i:] * np.cos(phi[i:]))
    return jacobian


def random_chain_urdf(rng, num_joints=6, with_prismatic=True):
    """Return a random 3-D serial chain (origins, rpy, axes; fixed joints in between) and names."""
    links = ['root']
    joints = []
    names = []
    parent = 'root'
    for index in range(num_joints):
        child = f'l{index}'
        links.append(child)
        joint_type = 'prismatic' if with_prismatic and index == 2 else 'revolute'
        name = f'q{index}'
        names.append(name)
        joints.append(_joint(name, joint_type, parent, child,
                             xyz=tuple(rng.uniform(-0.3, 0.3, 3)),
                             rpy=tuple(rng.uniform(-np.pi, np.pi, 3)),
                             axis=tuple(rng.normal(size=3)), limits=(-2.0, 2.0)))
        parent = child
        if index % 2 == 1:
            child = f'f{index}'
            links.append(child)
            joints.append(_joint(f'fixed{index}', 'fixed', parent, child,
                                 xyz=tuple(rng.uniform(-0.2, 0.2, 3)),
                                 rpy=tuple(rng.uniform(-np.pi, np.pi, 3))))
            parent = child
    links.append('tip')
    joints.append(_joint('tip_joint', 'fixed', parent, 'tip', xyz=(0.1, 0.05, 0.02)))
    return _robot(links, joints), names


def slide_then_turn_urdf(arm_m=0.3):
    """
    Return a slide along x ('slide', +-1 m) carrying a turn about z ('turn') and a tip.

    Chain 'world' -> 'tip', the tip ``arm_m`` along x beyond the turn: at q = 0 the slide's
    Jacobian column is x, the turn's ``arm_m`` y.
    """
    links = ['world', 'carriage', 'arm', 'tip']
    joints = [
        _joint('slide', 'prismatic', 'world', 'carriage', axis=(1, 0, 0), limits=(-1.0, 1.0)),
        _joint('turn', 'revolute', 'carriage', 'arm', axis=(0, 0, 1), limits=(-2.5, 2.5)),
        _joint('tip_joint', 'fixed', 'arm', 'tip', xyz=(arm_m, 0, 0)),
    ]
    return _robot(links, joints)
