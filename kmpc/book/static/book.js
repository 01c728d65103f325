// The book's one script: a click on an output figure opens it full size (figures are scaled to the column).
document.addEventListener("DOMContentLoaded", () => {
  document.querySelectorAll(".cell_output img").forEach((img) => {
    img.title = img.title || "open the figure full size";
    img.addEventListener("click", () => { window.location.href = img.src; });
  });
});
