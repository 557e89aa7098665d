"""Config groups every recipe shares, found through hydra's search path
(``hydra.searchpath: [pkg://compass_rl.conf]`` in each recipe's primary config): ``expert/``
holds one yaml per registered expert (:data:`compass_rl.expert.EXPERTS`)."""

# The groups' typed schemas (compass_rl/conf/schemas.py), stored in hydra's ConfigStore as
# soon as hydra reads this search path, so that every composed config is type-checked.
from compass_rl.conf.schemas import register_configs  # noqa: E402

register_configs()
