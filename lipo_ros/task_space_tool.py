"""
Offline task-space report: the worst tip deviation an eps configuration allows, and the inverse.

    ros2 run lipo_ros task_space_bound --urdf robot.urdf --base base_link --tip tool0
        [--params-file config/arm6_gripper.yaml] [--tolerance-mm 2 [--path-tolerance-mm 0.5]]
    python -m lipo_ros.task_space_tool ...   (the same, from a source tree or pip setup)

It searches the joint box (the configured position limits, else the URDF's) for the posture
where the eps bounds may move the tip most: uniform samples, stretched-out postures, then a
local ascent. The value at a posture is the bound of lipo_ros.core.task_space, which holds
exactly (beyond first order); the maximum over the box is what the search found, a lower
estimate of the true maximum that the local ascent makes tight in practice. The first-order
worst case max ||J eps|| and the paper's estimate max ||J||_2 * sqrt(n) * max eps are printed
next to it for comparison. With --tolerance-mm it prints the largest eps_blend_rad /
eps_path_rad (the configured per-joint shape scaled) that keep the tip within the tolerance at
every posture found, as YAML to paste into the parameters file.
"""

import argparse
import math
import sys
from typing import List, Optional

from lipo_ros.core.config import LipoConfig
from lipo_ros.core.kinematics import KinematicsError, SerialChain
from lipo_ros.core.task_space import (bound_objective, chain_limits, largest_scale, MM_PER_M,
                                      saturation_scale, spectral_objective, TaskSpaceBound,
                                      worst_configuration, WorstCase)
from lipo_ros.parameters import config_from_values, load_parameters_yaml
import numpy as np

# A scale found at one posture is re-checked over the whole box this many times at most.
MAX_VERIFY_ROUNDS = 6
# Scales aim this far below the tolerance, so the printed (exact) values never exceed it.
TOLERANCE_MARGIN = 1e-9


def _format_vector(values) -> str:
    return '[' + ', '.join(f'{v:.6g}' for v in values) + ']'


def _yaml_doubles(values) -> str:
    # Every element with a decimal point: rcl rejects a list that mixes 0 and 0.5.
    return '[' + ', '.join(repr(float(v)) for v in values) + ']'


class TaskSpaceStudy:
    """The worst-case search for one chain, joint box and eps configuration."""

    def __init__(self, bound: TaskSpaceBound, config: LipoConfig, samples: int, seed: int):
        self.bound = bound
        self.config = config
        self.samples = samples
        self.seed = seed
        self.lower, self.upper = chain_limits(bound, *config.position_limits())
        mask = config.smoothed_joint_mask
        # Passthrough joints are never perturbed (eps = 0 there), as in the timeline.
        self.eps_blend = np.where(mask, config.array('eps_blend_rad'), 0.0)[bound.columns]
        self.eps_path = np.where(mask, config.array('eps_path_rad'), 0.0)[bound.columns]

    def worst(self, eps_chain: np.ndarray, first_order: bool = False) -> WorstCase:
        """Return the posture where |eps| <= eps_chain may move the tip most (the bound)."""
        chain = self.bound.chain
        return worst_configuration(chain, bound_objective(chain, eps_chain, first_order),
                                   self.lower, self.upper, np.random.default_rng(self.seed),
                                   self.samples)

    def worst_spectral(self) -> WorstCase:
        """Return the posture with the largest ||J||_2 (the paper's sensitivity measure)."""
        chain = self.bound.chain
        return worst_configuration(chain, spectral_objective(chain), self.lower, self.upper,
                                   np.random.default_rng(self.seed), self.samples)

    def largest_scale_over_box(self, shape: np.ndarray, tolerance_m: float):
        """Return (s, worst case of s * shape): the largest multiple of shape within tol."""
        chain = self.bound.chain
        target = tolerance_m * (1.0 - TOLERANCE_MARGIN)
        worst = self.worst(shape)
        scale = largest_scale(chain, worst.configuration, shape, target)
        for _ in range(MAX_VERIFY_ROUNDS):
            # The worst posture can move a little as eps changes: search again, shrink again.
            check = self.worst(scale * shape)
            if check.value <= tolerance_m:
                return scale, check
            scale = min(scale, largest_scale(chain, check.configuration, shape, target))
        return scale, self.worst(scale * shape)


def _full_order(study: TaskSpaceStudy, chain_values: np.ndarray, configured: str) -> List[float]:
    """Put chain-joint values back into joint_names order; other joints keep their config."""
    values = study.config.array(configured).copy()
    values[study.bound.columns] = chain_values
    return [float(v) for v in values]


def report(study: TaskSpaceStudy, tolerance_mm: Optional[float],
           path_tolerance_mm: Optional[float], out=None) -> None:
    """Print the worst-case numbers and, with a tolerance, the YAML of the largest eps."""
    out = out or sys.stdout
    bound, config = study.bound, study.config
    num = bound.chain.num_joints
    print(f'chain: {bound.describe()}', file=out)
    source = 'configured position limits' if config.has_position_limits else 'URDF limits'
    print(f'joint box ({source}): lower {_format_vector(study.lower)}', file=out)
    print(f'                    upper {_format_vector(study.upper)}', file=out)
    spectral = study.worst_spectral()
    print(f'max ||J||_2 = {spectral.value:.4f} m/rad at q = '
          f'{_format_vector(spectral.configuration)}', file=out)
    print(f'search: {spectral.candidates} postures (uniform samples, seed {study.seed}, plus '
          'stretched-out ones) and a local ascent from the best 8', file=out)
    for zone, eps in (('blend zone', study.eps_blend), ('path', study.eps_path)):
        worst = study.worst(eps)
        attained = study.worst(eps, first_order=True)
        paper = spectral.value * math.sqrt(num) * float(np.max(eps))
        print(f'{zone}: eps {_format_vector(eps)} rad', file=out)
        print(f'  worst-case tip deviation {worst.value * MM_PER_M:.3f} mm (the bound, which '
              f'holds exactly, at the worst posture found: q = '
              f'{_format_vector(worst.configuration)})', file=out)
        print(f'  worst eps pattern to first order max ||J eps|| = '
              f'{attained.value * MM_PER_M:.3f} mm; paper estimate ||J||_2 sqrt(n) max eps = '
              f'{paper * MM_PER_M:.3f} mm', file=out)
    if tolerance_mm is None:
        return
    if not np.any(study.eps_blend > 0):
        print('\n# every chain joint has eps 0 (passthrough): nothing to scale', file=out)
        return
    blend_scale, blend_worst = study.largest_scale_over_box(study.eps_blend,
                                                            tolerance_mm / MM_PER_M)
    if blend_scale >= saturation_scale(bound.chain, study.eps_blend):
        print(f'\n# {tolerance_mm:g} mm is more than any eps can move the tip (the bound stops '
              f'growing at {blend_worst.value * MM_PER_M:.1f} mm, eps of half a turn): no eps '
              'limit follows from this tolerance', file=out)
        return
    if path_tolerance_mm is None:
        # One scale for both zones keeps the configured path/blend ratio; the bound grows
        # with every eps_i, so where eps_path <= eps_blend the path is within it too.
        path_tolerance_mm = tolerance_mm
        path_scale = blend_scale
        if np.any(study.eps_path > study.eps_blend):
            path_scale = min(blend_scale, study.largest_scale_over_box(
                study.eps_path, tolerance_mm / MM_PER_M)[0])
    else:
        path_scale, _ = study.largest_scale_over_box(study.eps_path,
                                                     path_tolerance_mm / MM_PER_M)
    blend, path = blend_scale * study.eps_blend, path_scale * study.eps_path
    path_worst = study.worst(path)
    print(f'\n# Largest eps (configured per-joint shape, scaled) keeping the tip within '
          f'{tolerance_mm:g} mm in the blend zone and {path_tolerance_mm:g} mm on the path;',
          file=out)
    print(f'# worst case found: {blend_worst.value * MM_PER_M:.4f} mm and '
          f'{path_worst.value * MM_PER_M:.4f} mm. Joints off the chain keep their values.',
          file=out)
    print('/**:\n  ros__parameters:', file=out)
    print(f'    eps_blend_rad: {_yaml_doubles(_full_order(study, blend, "eps_blend_rad"))}',
          file=out)
    print(f'    eps_path_rad: {_yaml_doubles(_full_order(study, path, "eps_path_rad"))}',
          file=out)


def build_parser() -> argparse.ArgumentParser:
    """Return the command-line parser."""
    parser = argparse.ArgumentParser(
        prog='task_space_bound', description=__doc__.split('\n\n')[0].strip(),
        formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--urdf', required=True, help='URDF file of the robot')
    parser.add_argument('--base', required=True, help='base link of the chain')
    parser.add_argument('--tip', required=True, help='tip link (tool frame)')
    parser.add_argument('--params-file', help='ROS 2 parameters YAML (joint_names, eps, '
                        'limits); default: the chain joints with the built-in eps')
    parser.add_argument('--node-name', default='lipo_smoother',
                        help='node section of the parameters file to read')
    parser.add_argument('--tolerance-mm', type=float,
                        help='print the largest eps keeping the tip within this (both zones, '
                        'unless --path-tolerance-mm is given)')
    parser.add_argument('--path-tolerance-mm', type=float,
                        help='separate tolerance for the path zone (after the blend)')
    parser.add_argument('--samples', type=int, default=20000, help='uniform samples')
    parser.add_argument('--seed', type=int, default=0, help='sampling seed')
    return parser


def main(argv=None) -> int:
    """Run the command line tool; return the exit status."""
    args = build_parser().parse_args(argv)
    for name in ('tolerance_mm', 'path_tolerance_mm'):
        value = getattr(args, name)
        if value is not None and not (math.isfinite(value) and value > 0):
            print(f'--{name.replace("_", "-")}: must be a positive number', file=sys.stderr)
            return 2
    if args.path_tolerance_mm is not None and args.tolerance_mm is None:
        print('--path-tolerance-mm needs --tolerance-mm (the blend-zone tolerance)',
              file=sys.stderr)
        return 2
    try:
        with open(args.urdf, 'r', encoding='utf-8') as stream:
            chain = SerialChain(stream.read(), args.base, args.tip)
        values = {'joint_names': list(chain.joint_names)}
        if args.params_file:
            values = load_parameters_yaml(args.params_file, args.node_name)
        config = config_from_values(values)
        bound = TaskSpaceBound(chain, config.joint_names)
    except (OSError, ValueError) as error:  # KinematicsError is a ValueError
        kind = 'URDF/chain' if isinstance(error, KinematicsError) else 'input'
        print(f'task_space_bound: {kind} error: {error}', file=sys.stderr)
        return 2
    report(TaskSpaceStudy(bound, config, args.samples, args.seed), args.tolerance_mm,
           args.path_tolerance_mm)
    return 0


if __name__ == '__main__':
    sys.exit(main())
