"""Config groups every recipe shares, found through hydra's search path
(``hydra.searchpath: [pkg://compass_rl.conf]`` in each recipe's primary config): ``expert/``
holds one yaml per registered expert (:data:`compass_rl.expert.EXPERTS`)."""
