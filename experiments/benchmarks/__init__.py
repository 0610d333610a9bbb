"""Speed and memory measurements, each into a Markdown file under experiments/results/."""
