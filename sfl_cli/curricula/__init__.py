"""Curricula: small strategies that choose the levels each PPO update trains on (SPEC §1, §2).
A new curriculum is one new module and one line in CURRICULA."""

from sfl_cli.curricula.accel import ACCEL, RobustACCEL
from sfl_cli.curricula.base import Curriculum
from sfl_cli.curricula.dr import DomainRandomisation
from sfl_cli.curricula.perfect_regret import PerfectRegret
from sfl_cli.curricula.plr import PLR, RobustPLR
from sfl_cli.curricula.sfl import SFL
from sfl_cli.errors import SflError

CURRICULA = {"dr": DomainRandomisation, "sfl": SFL, "plr": PLR, "robust-plr": RobustPLR, "accel": ACCEL,
             "robust-accel": RobustACCEL, "perfect-regret": PerfectRegret}


def make(method: str, env, env_params, config: dict) -> Curriculum:
    if method not in CURRICULA:
        raise SflError(f"unknown method {method!r}; choose one of: {', '.join(CURRICULA)}")
    return CURRICULA[method](env, env_params, config)
