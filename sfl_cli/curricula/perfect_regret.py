"""Perfect Regret, the oracle of paper §4.1–4.3: the SFL procedure with score 1 − p (`sfl.score` =
perfect_regret by default; any SFL score is accepted) on solvable levels only, both the scored
candidates and the fresh part of every training batch."""

from sfl_cli.curricula.sfl import SFL


class PerfectRegret(SFL):
    name = "perfect-regret"

    @classmethod
    def section_config(cls, env_cls):
        config = super().section_config(env_cls)
        config["sfl"]["score"] = "perfect_regret"
        return config

    def sample_levels(self, key, count: int):
        return self.sample_solvable_levels(key, count)
