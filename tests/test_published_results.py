"""docs/results/published_results.csv: the thesis' Tables 4.3, 4.5, 4.6 and 4.7 as data.

Tables 4.5 (latent dimension 16/32/48) and 4.6 (prediction horizon H 1/3/5/10) list per environment
the PPO baseline first (its setting and CTE dashed), then one KIPPO row per value of the varied
hyperparameter. The thesis does not say at which value the other hyperparameter is held; the
rows read here assume the per-environment selected value (Table 4.4: "the best-performing values
are reported"), as Table 4.3's KIPPO settings say: InvertedPendulum latent 32 / H 3, Hopper 48/3,
Walker2d 48/1, HalfCheetah 48/10, LunarLanderContinuous 48/5, BipedalWalker 48/3. What supports
this: the selected setting's row is the same in 4.5 and 4.6, it is the best mean in both tables,
and its mean and CTE mean equal Table 4.3's KIPPO row.

The thesis is NOT fully consistent: the selected rows of 4.5/4.6 carry other standard deviations
than Table 4.3 (and Table 4.7's all-losses row, which agrees with 4.3): EWMA std 3.15 vs 3.57
(InvertedPendulum), 88.78 vs 100.36 (Hopper), 254.65 vs 287.85 (Walker2d), 1053.22 vs 1203.42
(HalfCheetah), 7.32 vs 8.27 (LunarLander), 12.31 vs 13.91 (BipedalWalker), each about 0.88 of 4.3's,
and CTE std 0.003 vs 0.004 (Walker2d), 0.009 vs 0.011 (HalfCheetah), 0.006 vs 0.007 (LunarLander,
BipedalWalker). The baselines' std are the same in all tables. The CSV keeps each table's numbers
as printed; this file tests that the means agree and pins the std mismatch as it is.

The baseline rows of 4.5/4.6 have setting "baseline (Table 4.3)", not "baseline", so that
`kippo analyze --baseline published_results.csv` still finds one "baseline" PPO row per env and
source (Table 4.3's), and make_summary.py, which filters table == "4.3", gets its 12 rows.

Thesis line numbers below are of /work/shared/reference/kippo_thesis.txt (Table 4.5: lines
990-1017, Table 4.6: lines 1019-1052, Table 4.3: lines 871-880).
"""

import csv
import importlib.util
import os

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CSV = os.path.join(ROOT, "docs", "results", "published_results.csv")
THESIS_TXT = os.environ.get("KIPPO_THESIS_TXT", "/work/shared/reference/kippo_thesis.txt")
HEADER = ["source", "table", "env", "method", "setting", "final_ewma_mean", "final_ewma_std", "cte_mean",
          "cte_std", "seeds", "steps"]
ENVS = ["InvertedPendulum-v4", "Hopper-v4", "Walker2d-v4", "HalfCheetah-v4", "LunarLanderContinuous-v2",
        "BipedalWalker-v3"]
SELECTED = {"InvertedPendulum-v4": (32, 3), "Hopper-v4": (48, 3), "Walker2d-v4": (48, 1),
            "HalfCheetah-v4": (48, 10), "LunarLanderContinuous-v2": (48, 5), "BipedalWalker-v3": (48, 3)}
LATENTS, HORIZONS = (16, 32, 48), (1, 3, 5, 10)


def rows() -> list[dict]:
    with open(CSV, newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


def thesis(table: str) -> list[dict]:
    return [r for r in rows() if r["source"] == "kippo_thesis" and r["table"] == table]


def settings(env: str, table: str) -> list[str]:
    lat, h = SELECTED[env]
    if table == "4.5":
        return [f"latent={v} H={h}" for v in LATENTS]
    return [f"latent={lat} H={v}" for v in HORIZONS]


def get(table: str, env: str, setting: str) -> dict:
    found = [r for r in thesis(table) if r["env"] == env and r["setting"] == setting]
    assert len(found) == 1, (table, env, setting, found)
    return found[0]


def nums(r: dict) -> tuple:
    return tuple(r[k] for k in ("final_ewma_mean", "final_ewma_std", "cte_mean", "cte_std"))


def test_the_file_parses():
    with open(CSV, newline="", encoding="utf-8") as f:
        reader = csv.reader(f)
        assert next(reader) == HEADER
        body = list(reader)
    assert body and all(len(r) == len(HEADER) for r in body)
    for r in rows():
        float(r["final_ewma_mean"]), float(r["final_ewma_std"])
        assert (r["cte_mean"] == "") == (r["cte_std"] == "")
        if r["cte_mean"]:
            float(r["cte_mean"]), float(r["cte_std"])
        int(r["seeds"]), int(r["steps"])
    keys = [(r["source"], r["table"], r["env"], r["method"], r["setting"]) for r in rows()]
    assert len(keys) == len(set(keys)), "a (source, table, env, method, setting) twice"


def test_table_4_3_still_has_exactly_its_twelve_rows():
    t = thesis("4.3")
    assert len(t) == 12
    assert [r["setting"] for r in t if r["method"] == "PPO"] == ["baseline"] * 6
    # docs/results/make_summary.py reads it this way
    spec = importlib.util.spec_from_file_location("make_summary", os.path.join(ROOT, "docs", "results",
                                                                             "make_summary.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert set(mod.thesis()) == {(e, m) for e in ENVS for m in ("PPO", "KIPPO")}


@pytest.mark.parametrize("table", ["4.5", "4.6"])
def test_every_env_has_its_baseline_first_then_every_setting(table):
    t = thesis(table)
    assert [r["env"] for r in t] == [e for e in ENVS for _ in range(1 + (3 if table == "4.5" else 4))]
    for env in ENVS:
        mine = [r for r in t if r["env"] == env]
        base, kippo = mine[0], mine[1:]
        assert (base["method"], base["setting"], base["cte_mean"], base["cte_std"]) == (
            "PPO", "baseline (Table 4.3)", "", "")
        assert [r["method"] for r in kippo] == ["KIPPO"] * len(kippo)
        assert [r["setting"] for r in kippo] == settings(env, table)
        assert all(r["cte_mean"] != "" for r in kippo)
        assert all((r["seeds"], r["steps"]) == ("4", "1000000") for r in mine)
        # the baseline is Table 4.3's, number for number
        assert nums(base) == nums(get("4.3", env, "baseline"))


def test_spot_values_read_off_the_thesis():
    # Hopper-v4, Table 4.5 (thesis lines 998-1001) and Table 4.6 (lines 1028-1032); PPO 2315.43
    assert nums(get("4.5", "Hopper-v4", "baseline (Table 4.3)")) == ("2315.43", "226.87", "", "")  # 998
    assert nums(get("4.5", "Hopper-v4", "latent=16 H=3")) == ("1852.07", "420.11", "0.027", "0.004")  # 999
    assert nums(get("4.5", "Hopper-v4", "latent=32 H=3")) == ("2246.98", "207.23", "0.017", "0.002")  # 1000
    assert nums(get("4.5", "Hopper-v4", "latent=48 H=3")) == ("2520.53", "88.78", "0.017", "0.003")  # 1001
    assert nums(get("4.6", "Hopper-v4", "latent=48 H=1")) == ("2248.73", "497.23", "0.014", "0.001")  # 1029
    assert nums(get("4.6", "Hopper-v4", "latent=48 H=5")) == ("1824.19", "251.75", "0.021", "0.002")  # 1031
    assert nums(get("4.6", "Hopper-v4", "latent=48 H=10")) == ("1789.49", "132.21", "0.025", "0.002")  # 1032
    # others
    assert nums(get("4.5", "InvertedPendulum-v4", "latent=48 H=3")) == ("956.21", "53.01", "0.001", "0.000")  # 997
    assert nums(get("4.5", "Walker2d-v4", "latent=16 H=1")) == ("1728.42", "382.02", "0.083", "0.003")  # 1003
    assert nums(get("4.5", "HalfCheetah-v4", "latent=32 H=10")) == ("1434.47", "575.15", "0.117", "0.012")  # 1008
    assert nums(get("4.5", "BipedalWalker-v3", "latent=16 H=3")) == ("235.70", "6.48", "0.099", "0.003")  # 1015
    assert nums(get("4.6", "InvertedPendulum-v4", "latent=32 H=10")) == ("966.83", "39.91", "0.003", "0.000")  # 1027
    assert nums(get("4.6", "Walker2d-v4", "latent=48 H=3")) == ("2727.15", "434.72", "0.066", "0.013")  # 1035
    assert nums(get("4.6", "HalfCheetah-v4", "latent=48 H=3")) == ("1818.68", "524.06", "0.080", "0.020")  # 1040
    assert nums(get("4.6", "LunarLanderContinuous-v2", "latent=48 H=10")) == ("240.80", "48.79", "0.045",
                                                                              "0.008")  # 1047
    assert nums(get("4.6", "BipedalWalker-v3", "latent=48 H=10")) == ("233.00", "8.24", "0.101", "0.004")  # 1052


# Table 4.3's KIPPO std (lines 875-880) vs the std of the same setting in 4.5/4.6 (EWMA, CTE)
STD_43_VS_45 = {"InvertedPendulum-v4": (("3.57", "3.15"), ("0.000", "0.000")),
                "Hopper-v4": (("100.36", "88.78"), ("0.003", "0.003")),
                "Walker2d-v4": (("287.85", "254.65"), ("0.004", "0.003")),
                "HalfCheetah-v4": (("1203.42", "1053.22"), ("0.011", "0.009")),
                "LunarLanderContinuous-v2": (("8.27", "7.32"), ("0.007", "0.006")),
                "BipedalWalker-v3": (("13.91", "12.31"), ("0.007", "0.006"))}


@pytest.mark.parametrize("env", ENVS)
def test_the_selected_setting_is_table_4_3s_kippo_row_but_for_the_std(env):
    lat, h = SELECTED[env]
    setting = f"latent={lat} H={h}"
    k43 = [r for r in thesis("4.3") if r["env"] == env and r["method"] == "KIPPO"]
    assert len(k43) == 1 and k43[0]["setting"] == setting
    r45, r46 = get("4.5", env, setting), get("4.6", env, setting)
    assert nums(r45) == nums(r46)  # one experiment, printed twice
    # the means agree with Table 4.3; the std do not (see the docstring)
    assert (r45["final_ewma_mean"], r45["cte_mean"]) == (k43[0]["final_ewma_mean"], k43[0]["cte_mean"])
    (e43, e45), (c43, c45) = STD_43_VS_45[env]
    assert (k43[0]["final_ewma_std"], r45["final_ewma_std"]) == (e43, e45)
    assert (k43[0]["cte_std"], r45["cte_std"]) == (c43, c45)
    # Table 4.4: the selected values are the best-performing, in both tables
    for table in ("4.5", "4.6"):
        best = max((r for r in thesis(table) if r["env"] == env and r["method"] == "KIPPO"),
                   key=lambda r: float(r["final_ewma_mean"]))
        assert best["setting"] == setting, (table, env)


def test_kippo_analyze_still_takes_table_4_3s_baseline_without_notes():
    pd = pytest.importorskip("pandas")
    from kippo.experiments.analysis import AnalyzeConfig, baseline_table
    df = pd.DataFrame({"env": ["Hopper-v4", "LunarLanderContinuous-v3", "BipedalWalker-v3"]})
    base, notes = baseline_table(df, AnalyzeConfig(sweep_dir=".", baseline=CSV, baseline_source="kippo_thesis"))
    assert base == {"Hopper-v4": (2315.43, 226.87), "LunarLanderContinuous-v3": (208.38, 11.59),
                    "BipedalWalker-v3": (235.09, 19.03)}
    assert not any("baseline rows" in n for n in notes), notes


@pytest.mark.skipif(not os.path.exists(THESIS_TXT), reason=f"no thesis text at {THESIS_TXT}")
def test_every_row_equals_the_thesis_text():
    lines = open(THESIS_TXT, encoding="utf-8").read().splitlines()
    for table, first, last in (("4.5", 994, 1017), ("4.6", 1023, 1052)):
        assert lines[first - 5].startswith(f"Table {table}:")
        printed, env = [], None
        for line in lines[first - 1:last]:
            f = line.split("\t")
            assert len(f) == 6, line
            if f[0]:
                env = f[0].replace("LunarLanderCont.-v2", "LunarLanderContinuous-v2")
                printed.append((env, "PPO", "baseline (Table 4.3)", f[2], f[3], "", ""))
            else:
                v = int(float(f[1]))
                lat, h = SELECTED[env]
                s = f"latent={v} H={h}" if table == "4.5" else f"latent={lat} H={v}"
                printed.append((env, "KIPPO", s, f[2], f[3], f[4], f[5]))
        assert lines[last].strip() == ""
        ours = [(r["env"], r["method"], r["setting"]) + nums(r) for r in thesis(table)]
        assert ours == printed, table


def test_table_4_7_equals_the_thesis_text():
    """Table 4.7 (the loss ablation, lines 1058-1081): per environment the PPO baseline, then the
    rows rec, rec_latent, rec_latent_state (✓ / – for L_rec, L_pred-ls, L_pred-ss)."""
    lines = open(THESIS_TXT, encoding="utf-8").read().splitlines()
    assert lines[1053].startswith("Table 4.7:")
    names = {(True, False, False): "rec", (True, True, False): "rec_latent", (True, True, True): "rec_latent_state"}
    printed, env = [], None
    for line in lines[1057:1081]:
        f = line.split("\t")
        assert len(f) == 8, line
        if f[0]:
            env = f[0].replace("LunarLanderCont.-v2", "LunarLanderContinuous-v2")
            printed.append((env, "PPO", "baseline (Table 4.3)", f[4], f[5], "", ""))
        else:
            printed.append((env, "KIPPO", names[tuple(x == "✓" for x in f[1:4])], f[4], f[5], f[6], f[7]))
    assert [(r["env"], r["method"], r["setting"]) + nums(r) for r in thesis("4.7")] == printed
    # its all-losses row is Table 4.3's KIPPO row, std included (unlike Tables 4.5/4.6)
    t43 = {(r["env"], r["method"]): nums(r) for r in thesis("4.3")}
    for r in thesis("4.7"):
        if r["setting"] == "rec_latent_state":
            assert nums(r) == t43[(r["env"], "KIPPO")], r["env"]
