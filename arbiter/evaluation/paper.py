"""The paper's reported figures (Table I and the text of Sec. V), to print beside ours."""

TABLE_I = {
    "always-autonomous": {"cost": 45.6, "switches": 0.0, "human": 0.00},
    "always-human": {"cost": 43.2, "switches": 0.0, "human": 1.00},
    "performance-threshold": {"cost": 55.3, "switches": 0.92, "human": 0.41},
    "flipteam-theorem": {"cost": 40.5, "switches": 1.8, "human": 0.56},
}
