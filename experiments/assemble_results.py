"""Rebuild experiments/RESULTS.md from the per-topic result files (each written by its benchmark).

    python experiments/assemble_results.py

The part files under ``results/`` are the source: edit them, never RESULTS.md, and rerun this.
"""

from pathlib import Path

HERE = Path(__file__).resolve().parent
PARTS = [
    ("", "results/00_summary.md"),
    ("Environment (issue 2)", "results/env.md"),
    ("Maps and tasks (issue 2)", "results/maps.md"),
    ("MAPF-GPT port (issue 3)", "results/mapf_gpt.md"),
    ("STEAM (issue 4)", "results/steam.md"),
    ("Expert (issue 5)", "results/expert.md"),
    ("Training (issue 5)", "results/training.md"),
    ("Model card benchmark: checkpoint v1, with STEAM and CS-PIBT (issues 5, 7)", "results/model_card_v1.md"),
    ("Model card benchmark: checkpoint v2 (issue 14)", "results/model_card_v2.md"),
    ("Model card benchmark: checkpoint 2l64, the default (issue 14)", "results/model_card_2l64.md"),
    ("Evaluation (issue 6)", "results/evaluation.md"),
    ("Paper protocol (issue 6)", "results/paper.md"),
    ("STEAM vs CS-PIBT (issue 7)", "results/shield_comparison.md"),
    ("Shield speed (issue 7)", "results/shields.md"),
    ("STEAM fidelity (issue 12)", "results/steam_fidelity.md"),
    ("MAPF-GPT active fine-tuning (issue 14)", "results/ddg.md"),
    ("CPU stack (issue 15)", "results/cpu_stack.md"),
    ("PRIMAL2 (issue 11)", "results/primal2.md"),
]


def assemble() -> str:
    """The text of RESULTS.md from the parts (a missing part is an error, never silently skipped)."""
    out = []
    for title, rel in PARTS:
        p = HERE / rel
        if not p.exists():
            raise SystemExit(f"missing result part {p}")
        text = p.read_text().strip()
        if title:
            # demote the part's own headings one level under the section title
            text = "\n".join(("#" + line) if line.startswith("#") else line for line in text.splitlines())
            out.append(f"# {title}\n\n_Source: `experiments/{rel}`._\n\n{text}")
        else:
            out.append(text)
    return "\n\n".join(out) + "\n"


def main():
    (HERE / "RESULTS.md").write_text(assemble())
    print(f"wrote {HERE / 'RESULTS.md'}")


if __name__ == "__main__":
    main()
